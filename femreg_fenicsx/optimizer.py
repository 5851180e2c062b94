"""Joint estimation of Young's moduli and boundary forces with scipy's L-BFGS-B.

Two modes over the :class:`~femreg_fenicsx.reduced.ReducedFunctional`:

* ``"joint"`` (default): both blocks at once in scaled variables z = [ln E, f / s], with s
  the RMS of the initial forces. This removes the ~1000× gap between |∂Φ/∂E| and |∂Φ/∂F|
  that motivated the paper's alternation.
* ``"alternating"`` (the paper's): E and F blocks, ``block_iterations`` L-BFGS-B iterations
  each (default 3, measured), repeated, in the same scaled variables (``variables="raw"``:
  the paper's E and nodal forces). With ``hold="displacement"`` (default) the E block holds
  the force-node displacements rather than the forces (:class:`_HeldDisplacements`: the
  forces follow E through the Dirichlet-to-Neumann map, the gradient is the total one),
  comes first, and ends once E's Gauss–Newton step with the nodes held is below
  ``lnE_step_tol``; the run stops only in an F block, when that step and the force step are
  below their tolerances. ``hold="forces"``: the paper's (F first, forces held).

Initial forces follow the paper's section 3.5: each force node is moved onto its target by
the distance field (a Dirichlet condition), the problem is solved with the initial E, and the
reaction forces K u at those nodes are the initial F. The optional two-trial scheme restarts
from the recovered E with fresh initial forces.

Force basis: ``"nodal"`` (default, the paper's) leaves every force-node displacement free;
that is 3 N_force unknowns against one distance residual per moving vertex, so with noisy
targets the forces fit the noise and E is not determined to first order (any change of E
can be compensated by some force pattern). ``"polynomial"`` restricts the force-node
displacement to polynomials of degree ``force_degree`` (default 4: 3·25 − 6 unknowns on a
sphere) — smooth loads, which is what organs and the two spheres carry — and makes E
identifiable from noisy data.

Stopping: ``"paper"``: |∂Φ/∂E| < 1e-7 |E| and |∂Φ/∂F| < 1e-4 |F|. ``"scaled"`` (default),
every criterion a predicted step relative to its own scale, so none loses meaning when Φ is
insensitive to a parameter (large E): the Gauss–Newton step in ln E below ``lnE_step_tol``
for every free subdomain; the displacement the force gradient would still move the force
nodes by, RMS(S ∂Φ/∂F), below ``f_step_tol`` × the force-node displacement scale; and
likewise for the rigid translations (with force variables ``"force"`` the paper's F rule).
For noisy targets, ``noise_fraction`` (e.g. 0.1; default 0: off) floors both step
tolerances at that fraction of the uncertainty the residuals leave: σ̂/√(Gauss–Newton
curvature) for ln E and σ̂ per free force component, σ̂ the current RMS surface distance.
Off by default because σ̂ is the current misfit, not a noise level: on exact targets it can
stop a slow valley early (−0.24 % instead of < 0.1 % on a coarse Table 1 case).
Either way a run also stops when no descent direction is found or after
``max_iterations``.

Valleys (nodal forces, both modes): these rules judge ln E with the forces, or the force
nodes, held, and where E and the forces trade off along a flat valley they call a point
converged that E would still leave with the forces following. So a converged run is
checked with the profiled Gauss–Newton model (:meth:`ReducedFunctional.profiled_nodal`,
computed for the uncertainty anyway): if its ln E step is still significant
(:func:`_in_valley`), ln E takes it with the force nodes held, the forces are fitted anew
(``VALLEY_FIT_ITERATIONS`` L-BFGS-B iterations of an F block), and the point is kept if Φ
fell, the run going on from there; at most ``valley_steps`` times, each a ``"valley"``
record in the history (and a ``"valley undone"`` record where Φ did not fall). Measured on
Table 1 at mesh size 0.8: two cases that stopped at −0.18 % and −0.23 % (flagged) end
within 0.014 %, 187 → 223 iterations in all.

Every accepted iterate is recorded and written as it goes (``history.jsonl`` and an atomic
``state.npz`` checkpoint), so a killed run keeps all finished iterations; every evaluation
L-BFGS-B received and every stopping decision goes to ``evaluations.log`` (:class:`_EvalLog`),
and ``resume=True`` replays the checkpoint's trial from its start with those answers (no
solves) and continues, so it ends where the uninterrupted run ends (serially to the last
digits; without a log, from the checkpoint with a fresh L-BFGS memory).
"""

from __future__ import annotations

from mpi4py import MPI

import dataclasses
import hashlib
import json
import logging
import math
import os
import struct
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize

from femreg_fenicsx.collective import collective, on_rank0
from femreg_fenicsx.exceptions import FemregError, NewtonError, SceneError
from femreg_fenicsx.forward import DirichletToNeumann
from femreg_fenicsx.misfit import residuals, vertex_normals
from femreg_fenicsx.reduced import ProfiledLnE, ReducedFunctional
from femreg_fenicsx.scene import LOCKING_NU, is_integer, is_real

__all__ = ["EstimateOptions", "EstimationResult", "estimate", "initial_forces",
           "trust_warnings"]

log = logging.getLogger(__name__)

MODES = ("joint", "alternating", "profiled")
STOPPING = ("scaled", "paper")
FORCE_BASES = ("nodal", "polynomial", "laplace-beltrami")


@dataclasses.dataclass(kw_only=True)
class EstimateOptions:
    """Settings of :func:`estimate` (validated on construction)."""

    mode: str = "joint"
    #: L-BFGS-B iterations per block of the alternating mode: 3, measured (Table 1 at mesh
    #: size 0.6, holding displacements: 147 iterations, worst −0.028 %; on four cases 2: 126,
    #: 3: 66, 5: 94, 8: 95; holding forces, 2: 312 iterations, worst +0.24 %)
    block_iterations: int = 3
    #: what the E block of the alternation holds fixed (scaled variables with displacement
    #: force variables): ``"displacement"`` — the force-node displacements, the forces
    #: following E through the Dirichlet-to-Neumann map at each E (one more factorization
    #: per E), so an E step moves only what the held boundary does not fix; with a force
    #: basis the forces follow E along the joint Gauss–Newton response instead and the F
    #: block is whitened by its Gauss–Newton Hessian — or ``"forces"`` (the paper's: the
    #: forces held, so an E step also moves the force nodes off the targets the F block put
    #: them on). None (default): "displacement" for nodal forces, "forces" with a force
    #: basis (measured with the polynomial basis: Table 1's case 100 +0.09 % in 71
    #: iterations holding forces, −4.4 % and no descent direction after 175 holding
    #: displacements; the layered box from E 10 −18.6 % and −0.63 %, from 60 −0.02 % and
    #: −0.63 %)
    hold: str | None = None
    max_iterations: int = 300
    two_trial: bool = False
    stopping: str = "scaled"
    e_gradient_tol: float = 1e-7
    f_gradient_tol: float = 1e-4
    lnE_step_tol: float = 1e-5
    f_step_tol: float = 1e-4
    E_min_ratio: float = 1e-6
    maxcor: int = 20
    initial_forces: str = "dirichlet"
    force_variables: str = "displacement"
    force_basis: str = "nodal"
    force_degree: int = 4
    #: eigenfunctions per force boundary of force_basis="laplace-beltrami" (on a sphere
    #: (d + 1)² spans what polynomials of degree d do: 25 ≈ degree 4)
    force_modes: int = 25
    noise_fraction: float = 0.0
    #: noise level of the targets' normal distance for the reported standard deviations
    #: (None: estimated from the final residuals as sqrt(2Φ/(N − p)), measured 0.6–0.75×
    #: the true level on noisy spheres)
    noise: float | None = None
    #: what ``noise`` is, for the result's ``noise_source`` (default "given"; e.g. "voxel
    #: quantization" for label targets, :func:`femreg_fenicsx.imaging.segment.quantization_noise`)
    noise_label: str | None = None
    #: bounds of parameter controls (``ReducedFunctional(parameters=...)``) by parameter
    #: name; a parameter not listed is unbounded
    parameter_bounds: dict[str, tuple[float | None, float | None]] = dataclasses.field(
        default_factory=lambda: {"nu": (0.01, 0.4999)})
    #: ``"scaled"`` (ln E, forces as force-node displacements over their RMS: both modes)
    #: or ``"raw"`` (E and nodal forces as they are: the paper's alternation)
    variables: str = "scaled"
    #: the alternation with nodal forces, holding displacements: at most this many times,
    #: when the run has converged but the profiled Gauss–Newton model
    #: (:meth:`ReducedFunctional.profiled_nodal`) says ln E would still move with the forces
    #: following (a valley, see :func:`valley_warnings`), step ln E by it, fit the forces
    #: anew and optimize on from there, kept only if Φ fell (0: report the valley only).
    #: Measured on Table 1 at mesh size 0.6 from zero initial forces: worst error −0.176 %
    #: → −0.055 %, 19 → 28 iterations on the case that took it
    valley_steps: int = 3
    #: run again from a second start on the other side of the answer (the first run's E
    #: mirrored about its answer in ln E, at least a factor 2 away), report the lower Φ,
    #: and warn when the two ended more than a standard deviation apart (several minima of
    #: the misfit in E, or a valley the stopping rule called converged). None (default):
    #: on in the profiled mode, whose runs take a handful of iterations, off otherwise
    check_start: bool | None = None
    #: after the estimate, estimate again with a richer force basis (polynomial degree + 2,
    #: Laplace–Beltrami (⌊√k⌋ + 2)² modes: each contains the first), started at the answer,
    #: and warn when E moves by more than :data:`BASIS_CHECK_STDS` standard deviations: the
    #: basis, not the data, then decides E (:func:`basis_check`). Off by default (a second,
    #: warm-started estimate); a force basis only
    basis_check: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise SceneError(f"mode = {self.mode!r}, expected one of {MODES}")
        if self.hold is None:
            self.hold = "displacement" if self.force_basis == "nodal" else "forces"
        if self.hold not in ("displacement", "forces"):
            raise SceneError(f"hold = {self.hold!r}, expected 'displacement', 'forces' or None")
        if self.stopping not in STOPPING:
            raise SceneError(f"stopping = {self.stopping!r}, expected one of {STOPPING}")
        if self.force_variables not in ("displacement", "force"):
            raise SceneError(f"force_variables = {self.force_variables!r}, expected "
                             "'displacement' or 'force'")
        if self.force_basis not in FORCE_BASES:
            raise SceneError(f"force_basis = {self.force_basis!r}, expected one of {FORCE_BASES}")
        if self.variables not in ("scaled", "raw"):
            raise SceneError(f"variables = {self.variables!r}, expected 'scaled' or 'raw'")
        if self.force_basis != "nodal" and (self.variables != "scaled"
                                                 or self.force_variables != "displacement"
                                                 or self.stopping != "scaled"):
            raise SceneError(f"force_basis = {self.force_basis!r} needs variables = 'scaled', "
                             "force_variables = 'displacement' (it spans force-node "
                             "displacements) and stopping = 'scaled' (the paper's |dPhi/dF| "
                             "rule sees gradient components outside the basis), got variables "
                             f"= {self.variables!r}, force_variables = "
                             f"{self.force_variables!r}, stopping = {self.stopping!r}")
        if not is_integer(self.force_degree) or self.force_degree < 0:
            raise SceneError(f"force_degree = {self.force_degree!r}, expected an integer >= 0")
        self.force_degree = int(self.force_degree)
        if not is_integer(self.force_modes) or self.force_modes < 1:
            raise SceneError(f"force_modes = {self.force_modes!r}, expected an integer >= 1")
        self.force_modes = int(self.force_modes)
        if self.initial_forces not in ("dirichlet", "zero"):
            raise SceneError(f"initial_forces = {self.initial_forces!r}, expected 'dirichlet' or 'zero'")
        if not (is_real(self.noise_fraction) and self.noise_fraction >= 0
                and math.isfinite(self.noise_fraction)):
            raise SceneError(f"noise_fraction = {self.noise_fraction!r}, expected a number >= 0")
        self.noise_fraction = float(self.noise_fraction)
        if self.noise is not None:
            if not (is_real(self.noise) and self.noise > 0 and math.isfinite(self.noise)):
                raise SceneError(f"noise = {self.noise!r}, expected a number > 0 or None")
            self.noise = float(self.noise)
        for name in ("block_iterations", "max_iterations", "maxcor"):
            v = getattr(self, name)
            if not is_integer(v) or v < 1:
                raise SceneError(f"{name} = {v!r}, expected a positive integer")
            setattr(self, name, int(v))
        for name in ("e_gradient_tol", "f_gradient_tol", "lnE_step_tol", "f_step_tol",
                     "E_min_ratio"):
            v = getattr(self, name)
            if not (is_real(v) and v > 0 and math.isfinite(v)):
                raise SceneError(f"{name} = {v!r}, expected a positive number")
            setattr(self, name, float(v))
        if not isinstance(self.parameter_bounds, dict):
            raise SceneError(f"parameter_bounds = {self.parameter_bounds!r}, expected a dict "
                             "name → (lower, upper)")
        for name, b in self.parameter_bounds.items():
            ok = (isinstance(b, tuple | list) and len(b) == 2
                  and all(v is None or (is_real(v) and math.isfinite(v)) for v in b))
            if ok and None not in b:
                ok = b[0] < b[1]
            if not ok:
                raise SceneError(f"parameter_bounds[{name!r}] = {b!r}, expected (lower, upper) "
                                 "with lower < upper, each a finite number or None")
        self.parameter_bounds = {k: (None if b[0] is None else float(b[0]),
                                     None if b[1] is None else float(b[1]))
                                 for k, b in self.parameter_bounds.items()}
        if self.noise_label is not None and not isinstance(self.noise_label, str):
            raise SceneError(f"noise_label = {self.noise_label!r}, expected a string or None")
        if not is_integer(self.valley_steps) or self.valley_steps < 0:
            raise SceneError(f"valley_steps = {self.valley_steps!r}, expected an integer >= 0")
        self.valley_steps = int(self.valley_steps)
        if self.mode == "profiled" and self.force_basis == "nodal":
            raise SceneError("mode = 'profiled' needs a force basis (force_basis = "
                             "'polynomial' or 'laplace-beltrami'): with nodal forces the inner "
                             "fit would have one unknown per force dof")
        if self.check_start is None:
            self.check_start = self.mode == "profiled"
        if not isinstance(self.check_start, bool | np.bool_):
            raise SceneError(f"check_start = {self.check_start!r}, expected True, False or None")
        self.check_start = bool(self.check_start)
        if not isinstance(self.two_trial, bool | np.bool_):
            raise SceneError(f"two_trial = {self.two_trial!r}, expected True or False")
        self.two_trial = bool(self.two_trial)
        if not isinstance(self.basis_check, bool | np.bool_):
            raise SceneError(f"basis_check = {self.basis_check!r}, expected True or False")
        self.basis_check = bool(self.basis_check)
        if self.basis_check and self.force_basis == "nodal":
            raise SceneError("basis_check = True needs a force basis (force_basis = "
                             "'polynomial' or 'laplace-beltrami'): nodal forces have no richer "
                             "basis")


@dataclasses.dataclass
class EstimationResult:
    """What :func:`estimate` found."""

    E: dict[str, float]
    E_ratio: dict[str, float]
    x: np.ndarray
    phi: float
    rms_error: float
    iterations: int
    reason: str
    history: list[dict[str, Any]]
    timings: dict[str, float]
    trials: list[dict[str, Any]]
    #: linearized standard deviation of ln E per free subdomain, the forces profiled out,
    #: for residuals of standard deviation ``noise_level`` (nodal forces: under the prior
    #: that the force-node displacements are known to within their own RMS,
    #: :meth:`ReducedFunctional.profiled_nodal`)
    lnE_std: dict[str, float] | None = None
    #: the same for E / E_ref (lnE_std × E / E_ref)
    E_ratio_std: dict[str, float] | None = None
    #: the residual standard deviation used: EstimateOptions.noise ("given") or
    #: sqrt(2Φ/(N − p)) of the final residuals ("estimated"; measured 0.6–0.75× the true
    #: noise on noisy spheres, so the stds are then lower bounds); nodal forces: the final
    #: RMS surface distance ("final RMS", a lower bound: the forces fit part of the noise)
    noise_level: float | None = None
    noise_source: str | None = None
    #: why the estimate is not trustworthy (empty: none found); see :func:`trust_warnings`
    warnings: list[str] = dataclasses.field(default_factory=list)
    #: the estimate's own discretization error, from :func:`discretization_check` (None:
    #: not run)
    discretization_check: dict[str, Any] | None = None
    #: E with a richer force basis, from :func:`basis_check` (None: not run)
    basis_check: dict[str, Any] | None = None
    #: the parameter controls at the end, ``{"nu[core]": value}`` (empty: none asked for)
    parameters: dict[str, float] = dataclasses.field(default_factory=dict)
    #: their linearized standard deviations, forces profiled out (nodal forces: under their prior)
    parameter_std: dict[str, float] | None = None
    #: correlations between the material controls ("ln E[name]", "nu[core]", ...) above
    #: ``CORRELATION_LIMIT`` in size, forces profiled out (nodal forces: under their prior)
    correlations: dict[str, float] | None = None

    @property
    def trusted(self) -> bool:
        """No warning: converged, E off its bounds, the targets reached, E determined."""
        return not self.warnings

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("x")
        d["trusted"] = self.trusted
        return d


class _Stop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# --- initial forces ---------------------------------------------------------------------------

def initial_forces(rf: ReducedFunctional, E: np.ndarray | None = None,
                   theta: np.ndarray | None = None) -> np.ndarray:
    """The paper's initial guess: reactions of a Dirichlet solve that moves every force node
    onto its target. Uses the free E ``E`` (default: the scene's) and the parameter
    controls ``theta`` (default: their initial values). Collective."""
    fp = rf.fp
    x_E = rf.initial_controls()[rf.E_slice] if E is None else np.asarray(E, float)
    x = rf.join(x_E, np.zeros(rf.n_F), theta=theta)
    E_full, _ = rf.split(x)
    rf.set_parameters(x[rf.theta_slice])
    fp.set_E(E_full)
    prescribed = {}
    for bnd in fp.scene.boundaries_with("force"):
        if bnd.name not in rf.targets:
            raise FemregError(f"initial forces: force boundary {bnd.name!r} has no target to "
                              "move onto (make it a moving surface with a target, or use "
                              "initial_forces='zero')")
        nodes = fp.boundary_nodes(bnd.name)
        d, _ = residuals(nodes.coords, rf.targets[bnd.name])
        prescribed[bnd.name] = -d
    u, reactions = fp.solve_prescribed(prescribed)
    u.destroy()
    return rf.project_forces(reactions)


# --- history on disk --------------------------------------------------------------------------

_STATE_KEYS = ("x", "iteration", "trial", "elapsed", "trials")


class _Recorder:
    """History in memory, appended to ``history.jsonl`` and checkpointed to ``state.npz``.

    Every file step runs on rank 0 inside :func:`collective`, so a failure there (an
    unwritable directory, a full disk, a corrupt checkpoint) is raised on every rank. A new
    run refuses a directory holding another run's history or checkpoint unless
    ``overwrite``; a resumed one refuses a checkpoint of another problem (its
    ``fingerprint``: scene, mesh, targets and options).
    """

    def __init__(self, outdir: Path | None, comm: MPI.Comm, resume: bool, *,
                 overwrite: bool = False, fingerprint: dict[str, Any] | None = None) -> None:
        self.outdir = outdir
        self.comm = comm
        self.records: list[dict[str, Any]] = []
        self.state: dict[str, Any] | None = None
        self.fingerprint = fingerprint or {}
        if outdir is None:
            return
        self.hist_path = outdir / "history.jsonl"
        self.state_path = outdir / "state.npz"
        if resume:
            self.state, records = on_rank0(comm, f"--resume from {str(outdir)!r}", self._read)
            n = int(self.state["iteration"])
            self.records = [r for r in records if r["iteration"] <= n]
            with collective(comm, f"writing {str(self.hist_path)!r}"):
                if comm.rank == 0:  # drop records written after the last checkpoint
                    self._rewrite()
        else:
            with collective(comm, f"output directory {str(outdir)!r}"):
                if comm.rank == 0:
                    self._fresh(overwrite)

    def _fresh(self, overwrite: bool) -> None:
        found = [p.name for p in (self.hist_path, self.state_path) if p.exists()]
        if found and not overwrite:
            raise FemregError(f"output directory {str(self.outdir)!r} holds an earlier run "
                              f"({', '.join(found)}): pass overwrite=True (--overwrite) to "
                              "replace it or resume=True (--resume) to continue it")
        self.outdir.mkdir(parents=True, exist_ok=True)
        self.hist_path.write_text("")
        self.state_path.unlink(missing_ok=True)

    def _read(self) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        where = f"--resume: checkpoint {str(self.state_path)!r}"
        if not self.state_path.is_file():
            raise FemregError(f"{where} does not exist" if not self.state_path.exists()
                              else f"{where} is not a file")
        try:
            with np.load(self.state_path, allow_pickle=False) as z:
                state = {k: z[k] for k in z.files}
        except Exception as err:  # noqa: BLE001  (numpy/zipfile raise many types)
            raise FemregError(f"{where} cannot be read ({type(err).__name__}: {err}); it "
                              "cannot be resumed: start anew with --overwrite") from None
        missing = [k for k in _STATE_KEYS if k not in state]
        if missing:
            raise FemregError(f"{where} lacks {missing}: not a femreg checkpoint, or a "
                              "damaged one; start anew with --overwrite")
        stored = json.loads(str(state["fingerprint"])) if "fingerprint" in state else None
        if stored is None:
            log.warning("%s has no fingerprint (an older femreg): cannot check that it "
                        "belongs to this problem", where)
        elif self.fingerprint:
            differ = sorted(k for k in set(stored) | set(self.fingerprint)
                            if not _same(stored.get(k), self.fingerprint.get(k)))
            if differ:
                raise FemregError(f"{where} belongs to another problem: its {', '.join(differ)} "
                                  "differ from this run's; resume with the same scene, mesh, "
                                  "targets and options, or start anew with --overwrite")
        return state, self._read_history()

    def _read_history(self) -> list[dict[str, Any]]:
        if not self.hist_path.is_file():
            return []
        lines = self.hist_path.read_text().splitlines()
        records = []
        for k, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                if k == len(lines) - 1:  # a run killed while writing its last line
                    log.warning("%s: dropping its cut last line", self.hist_path)
                    continue
                raise FemregError(f"--resume: {str(self.hist_path)!r} line {k + 1} is not "
                                  "JSON; the history is damaged (start anew with "
                                  "--overwrite)") from None
        return records

    def _rewrite(self) -> None:
        tmp = self.hist_path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in self.records))
        tmp.replace(self.hist_path)

    def add(self, record: dict[str, Any], x: np.ndarray, extra: dict[str, Any]) -> None:
        self.records.append(record)
        if self.outdir is None:
            return
        with collective(self.comm, f"writing the checkpoint in {str(self.outdir)!r}"):
            if self.comm.rank == 0:
                self._write(record, x, extra)

    def _write(self, record: dict[str, Any], x: np.ndarray, extra: dict[str, Any]) -> None:
        with open(self.hist_path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        tmp = self.outdir / f".state.{os.getpid()}.npz"
        try:
            np.savez(tmp, x=x, iteration=record["iteration"],
                     fingerprint=json.dumps(self.fingerprint), **extra)
            tmp.replace(self.state_path)
        finally:
            tmp.unlink(missing_ok=True)


_LOG_MAGIC = b"FRE1"
_LOG_HEAD = struct.Struct("<4sQI")  # magic, payload length, crc32 of the payload


class _EvalLog:
    """Every evaluation L-BFGS-B received and every stopping decision, appended to
    ``evaluations.log`` as it goes, so that a resumed run replays its trial exactly.

    Events, in the order the optimizer made them: ``trial`` (a trial's start: its x and
    iteration count), ``scales`` (s_len, s_f, s_phi, s_c, s_theta, h_c), ``start`` (a
    block's starting z), ``e_scale`` / ``f_scale`` (an alternating block's scales of ln E
    and whitening of the force coefficients), ``eval`` (the z
    L-BFGS-B asked for, the scaled Φ and ∇Φ it got), ``decide`` (a stopping-rule answer)
    and ``value`` (a Φ the alternation compared). Each is a frame (magic, length, CRC-32,
    JSON header + float64 arrays) appended, flushed and fsync'ed by rank 0, so a run
    killed mid-write leaves a cut last frame, which reading drops (and truncates). The
    log grows by about 2 (size of z) doubles per evaluation: bounded by the evaluations
    the run makes. On resume rank 0 reads it and broadcasts it; :meth:`peek` then hands
    the recorded events back in order until the log ends or the optimizer asks for
    something else (a diverging replay, logged: the log is cut there and the run
    evaluates for real from that point).
    """

    def __init__(self, outdir: Path | None, comm: MPI.Comm, resume: bool) -> None:
        self.comm = comm
        self.path = None if outdir is None else outdir / "evaluations.log"
        self.events: list[dict[str, Any]] = []
        self.offsets: list[int] = []
        self.pos = 0
        self.replayed = 0
        if self.path is None:
            return
        if resume:
            self.events, self.offsets = on_rank0(comm, f"reading {str(self.path)!r}",
                                                 self._read)
        else:
            with collective(comm, f"writing {str(self.path)!r}"):
                if comm.rank == 0:
                    self.path.write_bytes(b"")

    @property
    def replaying(self) -> bool:
        return self.pos < len(self.events)

    def _read(self) -> tuple[list[dict[str, Any]], list[int]]:
        if not self.path.is_file():
            log.warning("%s does not exist (an older femreg?): the resumed run restarts "
                        "L-BFGS-B at the checkpoint (not an exact resume)", self.path)
            self.path.write_bytes(b"")
            return [], []
        data = self.path.read_bytes()
        events, offsets, k = [], [], 0
        while k + _LOG_HEAD.size <= len(data):
            magic, n, crc = _LOG_HEAD.unpack_from(data, k)
            body = data[k + _LOG_HEAD.size:k + _LOG_HEAD.size + n]
            if magic != _LOG_MAGIC or len(body) != n or zlib.crc32(body) != crc:
                break
            head, _, raw = body.partition(b"\n")
            ev = json.loads(head)
            arrays, a = ev.pop("_arrays"), 0
            for name, size in arrays:
                ev[name] = np.frombuffer(raw, dtype="<f8", count=size, offset=8 * a).copy()
                a += size
            events.append(ev)
            offsets.append(k)
            k += _LOG_HEAD.size + n
        if k < len(data):
            log.warning("%s: dropping a cut or damaged tail (%d bytes)", self.path,
                        len(data) - k)
            self._truncate(k)
        return events, offsets

    def _truncate(self, k: int) -> None:
        with open(self.path, "r+b") as f:
            f.truncate(k)
            f.flush()
            os.fsync(f.fileno())

    def seek_trial(self, trial: int) -> bool:
        """Position the replay at the last start of ``trial`` (False: the log has none)."""
        starts = [i for i, ev in enumerate(self.events)
                  if ev["tag"] == "trial" and ev["trial"] == trial]
        if not starts:
            self.pos = len(self.events)
            return False
        self.pos = starts[-1]
        return True

    def peek(self, tag: str) -> dict[str, Any] | None:
        """The next recorded event if it is a ``tag`` one; None at the end of the log (or
        on a different one: the replay diverged, see :meth:`diverge`)."""
        if not self.replaying:
            return None
        ev = self.events[self.pos]
        if ev["tag"] != tag:
            self.diverge(f"the optimizer asks for a {tag!r} event, the log has {ev['tag']!r}")
            return None
        return ev

    def advance(self) -> None:
        self.pos += 1
        self.replayed += 1
        if not self.replaying:
            log.info("replayed %d recorded events: continuing with real evaluations",
                     self.replayed)

    def diverge(self, why: str) -> None:
        log.warning("exact resume: the replay diverged after %d events (%s); evaluating for "
                    "real from here", self.replayed, why)
        if self.path is not None:
            with collective(self.comm, f"writing {str(self.path)!r}"):
                if self.comm.rank == 0:
                    self._truncate(self.offsets[self.pos])
        del self.events[self.pos:], self.offsets[self.pos:]

    def put(self, tag: str, arrays: dict[str, np.ndarray] | None = None, **scalars: Any) -> None:
        if self.path is None or self.replaying:
            return
        arrays = {k: np.ascontiguousarray(v, dtype="<f8").ravel() for k, v in
                  (arrays or {}).items()}
        head = json.dumps({"tag": tag, **scalars,
                           "_arrays": [[k, int(v.size)] for k, v in arrays.items()]})
        body = head.encode() + b"\n" + b"".join(v.tobytes() for v in arrays.values())
        with collective(self.comm, f"writing {str(self.path)!r}"):
            if self.comm.rank == 0:
                with open(self.path, "ab") as f:
                    f.write(_LOG_HEAD.pack(_LOG_MAGIC, len(body), zlib.crc32(body)) + body)
                    f.flush()
                    os.fsync(f.fileno())

    def replay(self, tag: str, compute: Callable[[], Any]) -> Any:
        """A recorded scalar (a stopping decision, a Φ) in replay, else ``compute()``
        recorded."""
        ev = self.peek(tag)
        if ev is not None:
            self.advance()
            return ev["v"]
        v = compute()
        self.put(tag, v=v if isinstance(v, bool | float) else
                 (bool(v) if isinstance(v, np.bool_) else float(v)))
        return v

    def recorded(self, tag: str, key: str, compute: Callable[[], np.ndarray], *,
                 optional: bool = False) -> np.ndarray:
        """A recorded array (the ``key`` array of a ``tag`` event) in replay, else
        ``compute()`` recorded (flattened; the caller reshapes). ``optional``: an event
        older logs lack — their replay recomputes it instead of diverging."""
        if optional and self.replaying and self.events[self.pos]["tag"] != tag:
            return compute()
        ev = self.peek(tag)
        if ev is not None:
            self.advance()
            return ev[key].copy()
        v = compute()
        self.put(tag, {key: v})
        return v


def _same_point(a: np.ndarray, b: np.ndarray) -> bool:
    """Two requested points equal (bitwise, or to 1e-13 relative)."""
    if a.shape != b.shape:
        return False
    if np.array_equal(a, b):
        return True
    return bool(np.linalg.norm(a - b) <= 1e-13 * max(np.linalg.norm(a), 1e-300))


def _fingerprint(rf: ReducedFunctional, opts: EstimateOptions) -> dict[str, Any]:
    """What defines an estimation problem, to refuse resuming another one: digests of the
    scene and the options (all but ``max_iterations``, which a resumed run may raise), and
    for the mesh and each target their counts, a digest of their connectivity and the
    moments of their points in units of the scene's size (compared to 1e-7: the same
    problem read or computed again, e.g. on other ranks or with threaded BLAS, differs in
    the last digits). The same on every rank."""

    def digest(*parts: Any) -> str:
        h = hashlib.sha256()
        for p in parts:
            h.update(np.ascontiguousarray(p).tobytes() if isinstance(p, np.ndarray)
                     else repr(p).encode())
        return h.hexdigest()[:16]

    fp = rf.fp
    X = np.concatenate([nodes.coords for nodes in fp.surfaces.values()])
    unit = float(np.linalg.norm(X.max(axis=0) - X.min(axis=0))) or 1.0

    def moments(P: np.ndarray) -> list[float]:
        P = np.asarray(P, dtype=float) / unit
        c = P.mean(axis=0)
        Q = P - c
        return [*c, *(Q.T @ Q / len(P))[np.triu_indices(3)], *P.min(axis=0), *P.max(axis=0)]

    targets: dict[str, Any] = {}
    for name in sorted(rf.targets):
        t = rf.targets[name]
        if hasattr(t, "vertices"):
            T = np.sort(np.asarray(t.triangles), axis=1)  # any triangle order, any rotation
            targets[name] = [len(t.vertices), digest(T[np.lexsort(T.T[::-1])]),
                             *moments(t.vertices)]
        else:  # a distance map
            targets[name] = [list(np.shape(t.values)), *moments(np.reshape(t.values, (-1, 3)))]
    # (valley_steps too: a run continued with another count replays up to where it differs)
    options = {k: v for k, v in dataclasses.asdict(opts).items()
               if k not in ("max_iterations", "valley_steps")}
    if rf.n_theta:  # which parameters are controls belongs to the problem
        options["parameter_controls"] = rf.theta_names
    else:
        options.pop("parameter_bounds")
    scene = fp.scene
    return {
        "scene": digest(scene.name, [dataclasses.asdict(sd) for sd in scene.subdomains],
                        [dataclasses.asdict(b) for b in scene.boundaries]),
        "options": digest(sorted(options.items())),
        "mesh": [fp.dofs, *(fp.surfaces[n].size for n in sorted(fp.surfaces)),
                 fp.forces.coords.shape[0], *moments(X), *moments(fp.forces.coords)],
        "targets": targets,
    }


def _same(a: Any, b: Any, tol: float = 1e-7) -> bool:
    """Fingerprint parts equal: strings and integers exactly, floats to ``tol``."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k], tol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, int | float) and isinstance(b, int | float) and abs(a - b) <= tol
    return a == b


# --- scaled variables -------------------------------------------------------------------------

def _theta_to_z(name: str, v: np.ndarray | float, s: np.ndarray | float) -> np.ndarray:
    """Scaled optimizer variable of a parameter control: ν as τ = ln((1 + ν)/(1 − 2ν)) =
    ln(3K/2G) (the bulk-to-shear ratio: the incompressible limit is at τ → ∞, not a step of
    0.2 away), any other parameter as θ / s (s: its starting magnitude)."""
    v = np.asarray(v, dtype=float)
    return np.log((1 + v) / (1 - 2 * v)) if name == "nu" else v / s


def _theta_of_z(name: str, z: np.ndarray | float, s: np.ndarray | float) -> np.ndarray:
    z = np.asarray(z, dtype=float)
    if name == "nu":
        e = np.exp(np.minimum(z, 700.0))
        return (e - 1) / (1 + 2 * e)
    return z * s


def _dtheta_dz(name: str, v: np.ndarray | float, s: np.ndarray | float) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return (1 + v) * (1 - 2 * v) / 3 if name == "nu" else np.asarray(s, dtype=float) + 0 * v


class _Variables:
    """Map between controls x = [E, f, c] and the optimizer variables z of a block.

    Scaled (joint mode): ln E, f / s_f (or w / s_w with f = S w, S the Dirichlet-to-Neumann
    map of the force nodes at the block's initial E: forces parametrized by the boundary
    displacement they produce, which makes the force block well conditioned), c / s_c.
    With a force basis B (orthonormal columns, displacement variables only) the force
    variables are the coefficients θ / s_w of w = B θ. The F block carries the rigid-body
    coefficients c too.
    """

    def __init__(self, rf: ReducedFunctional, block: str, scaled: bool, s_f: float,
                 s_c: float, dtn: DirichletToNeumann | None = None,
                 basis: np.ndarray | None = None, s_theta: np.ndarray | None = None,
                 s_E: np.ndarray | None = None, T_F: np.ndarray | None = None) -> None:
        self.rf, self.block, self.scaled, self.dtn = rf, block, scaled, dtn
        # force coefficients θ / s_w = T_F z (a force basis, scaled only; identity unless
        # given: the alternation's F block whitens them by their Gauss–Newton Hessian)
        self.T_F = T_F if scaled and basis is not None and dtn is not None else None
        self._T_F_inv = None if self.T_F is None else np.linalg.inv(self.T_F)
        # ln E in units of s_E (scaled only; 1 unless given: the alternation's E block puts
        # its Gauss–Newton step at one unit, where L-BFGS-B's first step goes)
        self.s_E = np.ones(rf.n_E) if s_E is None or not scaled else np.asarray(s_E, float)
        self.basis = basis if dtn is not None else None
        self.s_f, self.s_c = s_f, s_c
        self.s_theta = np.ones(rf.n_theta) if s_theta is None else np.asarray(s_theta, float)
        self.has_E = block in ("E", "EF") and rf.n_E > 0
        self.has_F = block in ("F", "EF") and rf.n_F > 0
        self.has_c = block in ("F", "EF") and rf.n_c > 0
        self.has_theta = block in ("E", "EF") and rf.n_theta > 0
        n_f = (self.basis.shape[1] if self.basis is not None else rf.n_F) if self.has_F else 0
        n_e = rf.n_E if self.has_E else 0
        self.zE = slice(0, n_e)
        self.zF = slice(n_e, n_e + n_f)
        self.zc = slice(n_e + n_f, n_e + n_f + (rf.n_c if self.has_c else 0))
        self.zT = slice(self.zc.stop, self.zc.stop + (rf.n_theta if self.has_theta else 0))
        self.size = self.zT.stop

    def z_of(self, x: np.ndarray) -> np.ndarray:
        rf, z = self.rf, np.zeros(self.size)
        if self.has_E:
            E = x[rf.E_slice]
            z[self.zE] = np.log(E) / self.s_E if self.scaled else E
        if self.has_F:
            f = x[rf.F_slice]
            w = self.dtn.displacement_of(f) if self.dtn is not None else f
            if self.basis is not None:
                w = self.basis.T @ w
            z[self.zF] = w / self.s_f if self.scaled else w
            if self._T_F_inv is not None:
                z[self.zF] = self._T_F_inv @ z[self.zF]
        if self.has_c:
            c = x[rf.c_slice]
            z[self.zc] = c / self.s_c if self.scaled else c
        if self.has_theta:
            t = x[rf.theta_slice]
            z[self.zT] = ([_theta_to_z(n, v, s) for (n, _), v, s in
                           zip(rf.theta, t, self.s_theta)] if self.scaled else t)
        return z

    def x_of(self, z: np.ndarray, x_base: np.ndarray) -> np.ndarray:
        rf, x = self.rf, x_base.copy()
        z = np.asarray(z, dtype=float)
        if self.has_E:
            x[rf.E_slice] = np.exp(z[self.zE] * self.s_E) if self.scaled else z[self.zE]
        if self.has_F:
            w = z[self.zF] * self.s_f if self.scaled else z[self.zF].copy()
            if self.T_F is not None:
                w = self.T_F @ w
            if self.basis is not None:
                w = self.basis @ w
            x[rf.F_slice] = self.dtn.apply(w) if self.dtn is not None else w
        if self.has_c:
            x[rf.c_slice] = z[self.zc] * self.s_c if self.scaled else z[self.zc]
        if self.has_theta:
            x[rf.theta_slice] = ([_theta_of_z(n, v, s) for (n, _), v, s in
                                  zip(rf.theta, z[self.zT], self.s_theta)]
                                 if self.scaled else z[self.zT])
        return x

    def grad_z(self, x: np.ndarray, gx: np.ndarray) -> np.ndarray:
        rf, g = self.rf, np.zeros(self.size)
        if self.has_E:
            gE = gx[rf.E_slice]
            g[self.zE] = gE * x[rf.E_slice] * self.s_E if self.scaled else gE
        if self.has_F:
            gF = gx[rf.F_slice]
            if self.dtn is not None:
                gF = self.dtn.apply(gF)  # S is symmetric
            if self.basis is not None:
                gF = self.basis.T @ gF
            g[self.zF] = gF * self.s_f if self.scaled else gF
            if self.T_F is not None:
                g[self.zF] = self.T_F.T @ g[self.zF]
        if self.has_c:
            gc = gx[rf.c_slice]
            g[self.zc] = gc * self.s_c if self.scaled else gc
        if self.has_theta:
            gt = gx[rf.theta_slice]
            g[self.zT] = ([gk * _dtheta_dz(n, v, s) for (n, _), gk, v, s in
                           zip(rf.theta, gt, x[rf.theta_slice], self.s_theta)]
                          if self.scaled else gt)
        return g

    def bounds(self, E_min: float, parameter_bounds: dict[str, tuple[float | None, float | None]]
               ) -> list[tuple[float | None, float | None]]:
        n_e = self.zE.stop - self.zE.start
        lo = list(math.log(E_min) / self.s_E[:n_e]) if self.scaled else [E_min] * n_e
        out = [(v, None) for v in lo] + [(None, None)] * (self.zT.start - self.zE.stop)
        if self.has_theta:
            for (name, _), s in zip(self.rf.theta, self.s_theta):
                b = parameter_bounds.get(name, (None, None))
                out.append(tuple(None if v is None else
                                 (float(_theta_to_z(name, v, s)) if self.scaled else v)
                                 for v in b))
        return out


class _RememberingDtN:
    """The Dirichlet-to-Neumann map S of a trial, remembering the last force-node
    displacements it mapped: ``displacement_of(S w)`` returns that w exactly and without a
    solve, and so does ``apply`` of a w it has mapped (on several ranks a fresh solve
    differs in the last bits, and the reduced functional's cache would miss). An
    alternating run needs it: its F block starts from the forces the previous blocks left,
    while the forward problem is no longer at the E of S (which
    :meth:`DirichletToNeumann.displacement_of` needs)."""

    def __init__(self, dtn: DirichletToNeumann, keep: int = 64) -> None:
        self.dtn, self.keep = dtn, keep
        self._pairs: list[tuple[np.ndarray, np.ndarray]] = []

    def apply(self, w: np.ndarray) -> np.ndarray:
        # the stopping rule maps the gradient the last evaluation mapped already (one DtN
        # solve per iteration saved)
        for fk, wk in reversed(self._pairs):
            if np.array_equal(wk, w):
                return fk.copy()
        f = self.dtn.apply(w)
        self._pairs.append((f.copy(), np.array(w, dtype=float, copy=True)))
        del self._pairs[:-self.keep]
        return f

    def displacement_of(self, f: np.ndarray) -> np.ndarray:
        """The w of f (remembered, or solved: the forward problem moved back to the map's E
        first if it is elsewhere, a refactorization — the joint mode after a valley step)."""
        for fk, wk in reversed(self._pairs):
            if np.array_equal(fk, f):
                return wk.copy()
        fp = self.dtn.fp
        if not np.array_equal(fp.E, self.dtn.E0):
            fp.set_E(self.dtn.E0)
        return self.dtn.displacement_of(f)

    def destroy(self) -> None:
        self.dtn.destroy()


class _DtNAtCurrent:
    """The Dirichlet-to-Neumann map at the current (E, θ) of an alternating run that holds
    force-node displacements: :meth:`at` moves the forward problem to x's E and θ and
    rebuilds the map (one factorization of the constrained K) when either changed. Starts
    with the trial's map; owns (and destroys) whichever it holds."""

    def __init__(self, rf: ReducedFunctional, first: _RememberingDtN) -> None:
        self.rf, self.cur = rf, first
        self._key = self._now()

    def _now(self) -> tuple[np.ndarray, np.ndarray]:
        return self.rf.fp.E.copy(), self.rf._current_theta().copy()

    def at(self, x: np.ndarray) -> _RememberingDtN:
        rf = self.rf
        E, _ = rf.split(x)
        if rf.n_theta:
            rf.set_parameters(x[rf.theta_slice])
        if not np.array_equal(E, rf.fp.E):
            rf.fp.set_E(E)
        key = self._now()
        if not (np.array_equal(key[0], self._key[0]) and np.array_equal(key[1], self._key[1])):
            # a new factorization: moving the map by CG on the kept one (as K's
            # reuse="krylov" route) was measured slower, 146 s against 55 s on Table 1 at
            # 3939 dofs and 176 s against 142 s on one case at 55k dofs
            self.cur.destroy()
            self.cur = _RememberingDtN(rf.fp.dirichlet_to_neumann())
            self._key = key
        return self.cur

    def destroy(self) -> None:
        self.cur.destroy()


class _HeldDisplacements:
    """The E block of the alternation with the force-node displacements w held.

    At block start w is the force-node displacement of x_base's solution; at any E (and θ)
    the forces are f(E) = f_base + D(E) w − D(E_base) w, D the Dirichlet-to-Neumann map (so
    f(E_base) = f_base exactly, and for P1 f(E) = D(E) w: the force nodes stay where the F
    block left them). The gradient in E is the total one, ∂Φ/∂E + (∂f/∂E)ᵀ ∂Φ/∂f
    (:func:`_held_gradient`).
    """

    def __init__(self, rf: ReducedFunctional, dtns: _DtNAtCurrent, x_base: np.ndarray) -> None:
        self.rf, self.dtns = rf, dtns
        self.w = rf.fp.restrict_to_forces(rf.evaluate(x_base).u)
        self.f_base = x_base[rf.F_slice].copy()
        self._base = np.concatenate([x_base[rf.E_slice], x_base[rf.theta_slice]])
        self.f0 = dtns.at(x_base).apply(self.w)

    def controls(self, x: np.ndarray) -> np.ndarray:
        """x with its forces replaced by f(E, θ) of x's E and θ (exactly f_base at the
        block's E and θ: a parallel solve need not repeat to the last bit). Collective."""
        x = x.copy()
        rf = self.rf
        if np.array_equal(np.concatenate([x[rf.E_slice], x[rf.theta_slice]]), self._base):
            x[rf.F_slice] = self.f_base
        else:
            x[rf.F_slice] = self.f_base + (self.dtns.at(x).apply(self.w) - self.f0)
        return x


class _ProfiledResponse:
    """The E block of the alternation with a force basis: the basis coefficients and the
    rigid coefficients c follow ln E along the Gauss–Newton response of the joint model at
    the block's start, [a; c](E) = [a; c]_base + R (ln E − ln E_base) with
    R = −H_rr⁻¹ H_rE (forces f = f_base + S B s_w a, S the map at the block's E): where E and
    the forces trade off along a valley (a box's flat loaded face), the block moves along
    it instead of across. The gradient in ln E is the total one, ∂Φ/∂ln E + Rᵀ ∂Φ/∂[a; c];
    ``curvature`` is the profiled Gauss–Newton curvature (the Schur complement), used to
    scale ln E. Costs m + n_E + n_c re-solves at the block's start. Collective."""

    def __init__(self, rf: ReducedFunctional, x_base: np.ndarray, directions: np.ndarray
                 ) -> None:
        self.rf = rf
        self.dirs = np.asarray(directions, dtype=float)  # S B s_w: nodal forces per coefficient
        m = self.dirs.shape[1]
        H = rf.profiled_lnE(x_base, self.dirs).hessian
        n_e, n_r = rf.n_E, m + rf.n_c
        iE, iR = np.arange(n_e), np.arange(n_e, n_e + n_r)
        H_rr_inv = np.linalg.pinv(H[np.ix_(iR, iR)], rcond=1e-12, hermitian=True)
        H_rE = H[np.ix_(iR, iE)]
        self.R = -H_rr_inv @ H_rE
        self.curvature = np.diag(H[np.ix_(iE, iE)] + H_rE.T @ self.R).copy()
        self.m = m
        self.x_base = x_base.copy()
        self.lnE0 = np.log(x_base[rf.E_slice])

    def controls(self, x: np.ndarray) -> np.ndarray:
        rf, x = self.rf, x.copy()
        d = np.log(x[rf.E_slice]) - self.lnE0
        if not np.any(d):
            x[rf.F_slice] = self.x_base[rf.F_slice]
            x[rf.c_slice] = self.x_base[rf.c_slice]
            return x
        resp = self.R @ d
        x[rf.F_slice] = self.x_base[rf.F_slice] + self.dirs @ resp[:self.m]
        x[rf.c_slice] = self.x_base[rf.c_slice] + resp[self.m:]
        return x

    def gradient(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        rf, g = self.rf, g.copy()
        g_resp = np.concatenate([self.dirs.T @ g[rf.F_slice], g[rf.c_slice]])
        g[rf.E_slice] += (self.R.T @ g_resp) / x[rf.E_slice]
        return g


def _following_steps(rf: ReducedFunctional, held: Any, dtns: _DtNAtCurrent, x: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Newton steps of ln E (and curvatures) at x with the forces following as the E
    block ``held`` makes them: along a :class:`_ProfiledResponse` (its block-start profiled
    curvature), else with the force nodes held (:func:`_held_gradient`). Collective."""
    if isinstance(held, _ProfiledResponse):
        gE = held.gradient(x, rf.gradient(x))[rf.E_slice]
        curv = held.curvature
        return np.abs(gE * x[rf.E_slice]) / np.maximum(curv, 1e-300), curv
    _, st, curv = _held_gradient(rf, dtns.at(x).dtn, x, rf.gradient(x), steps=True)
    return st, curv


def _held_gradient(rf: ReducedFunctional, dtn: DirichletToNeumann, x: np.ndarray,
                   g: np.ndarray, *, steps: bool = False
                   ) -> np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Φ's gradient in E and θ at x with the force-node displacements w of x's solution held
    (the forces following through the Dirichlet-to-Neumann map ``dtn``, at x's E):
    ∂Φ/∂θ_j + (∂f/∂θ_j)ᵀ ∂Φ/∂f with ∂f/∂θ_j from :meth:`DirichletToNeumann.derivative`, one
    triangular solve each (g: the gradient at fixed forces). ``steps``: also the
    Gauss–Newton steps of ln E_j with w held, |E_j ∂Φ/∂E_j| / Σ_v |(∂d/∂p) ∂u_v/∂ln E_j|²,
    and those curvatures — how far E would still move once the force nodes stay where the
    forces put them (the F-held step of :meth:`ReducedFunctional.lnE_gauss_newton_steps`
    calls a valley where E and the forces trade off converged). Collective."""
    w = rf.fp.restrict_to_forces(rf.evaluate(x).u)
    g = g.copy()
    gF = g[rf.F_slice]
    E, _ = rf.split(x)
    dus = []
    for k, j in enumerate(rf._free):
        du = dtn.K0.createVecLeft() if steps else None
        g[rf.E_slice.start + k] += float(gF @ dtn.derivative(int(j), w=w, du=du))
        if du is not None:
            du.scale(float(E[j]))
            dus.append(du)
    for k, (name, j) in enumerate(rf.theta):
        g[rf.theta_slice.start + k] += float(gF @ dtn.derivative(int(j), name, w=w))
    if not steps:
        return g
    curv = rf.curvatures_along(x, dus)
    for du in dus:
        du.destroy()
    gE = E[rf._free] * g[rf.E_slice]
    st = np.where(curv > 0, np.abs(gE) / np.where(curv > 0, curv, 1.0), np.inf)
    return g, st, curv


def _whitening(rf: ReducedFunctional, x: np.ndarray, directions: np.ndarray, s_phi: float
               ) -> np.ndarray:
    """T with Tᵀ H T = I on the span H sees (H: the Gauss–Newton Hessian of Φ / s_φ in the
    scaled force coefficients θ / s_w of w = B θ at x, ``directions`` = S B s_w their nodal
    forces, from the joint Gauss–Newton model;
    eigenvalues below 1e-4 of the largest held at that floor: measured on the layered box
    from E 10, 1e-10 let L-BFGS-B's first steps run along directions the targets barely see
    and ended at −35 %, 1e-2 whitened too little). Collective."""
    m = directions.shape[1]
    prof = rf.profiled_lnE(x, directions)
    H = prof.hessian[rf.n_E:rf.n_E + m, rf.n_E:rf.n_E + m] / s_phi
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    lam = np.maximum(lam, 1e-4 * max(float(lam.max()), 1e-300))
    return V / np.sqrt(lam)


# --- the driver -------------------------------------------------------------------------------

def estimate(rf: ReducedFunctional, options: EstimateOptions | None = None, *,
             outdir: Path | str | None = None, resume: bool = False, overwrite: bool = False,
             x0: np.ndarray | None = None,
             on_iteration: Callable[[dict[str, Any]], None] | None = None) -> EstimationResult:
    """Estimate E (free subdomains) and nodal forces by minimizing Φ. Collective.

    Args:
        rf: The reduced functional (forward problem + targets).
        options: Settings (defaults: joint mode, scaled stopping).
        outdir: Where history and checkpoints are written as the run goes.
        resume: Continue from ``outdir``'s checkpoint (refused if it belongs to another
            scene, mesh, target set or options).
        overwrite: Replace the history and checkpoint of an earlier run in ``outdir``
            (refused without it).
        x0: Initial controls (default: scene E and the paper's initial forces).
        on_iteration: Called with each iteration record (e.g. a progress display).
    """
    opts = options or EstimateOptions()
    comm = rf.fp.comm
    out = Path(outdir) if outdir is not None else None
    if resume and out is None:
        raise FemregError("estimate: resume=True needs the outdir of the run to resume")
    if resume and overwrite:
        raise FemregError("estimate: give at most one of resume and overwrite")
    rec = _Recorder(out, comm, resume, overwrite=overwrite,
                    fingerprint=_fingerprint(rf, opts) if out is not None else None)
    # the profiled mode's outer points are functions of E alone: it resumes from the
    # checkpoint's E and damping, with no evaluation log to replay
    elog = _EvalLog(out if opts.mode != "profiled" else None, comm, resume)
    t_start = time.perf_counter()
    E_ref = rf.fp.scene.reference.E
    E_min = opts.E_min_ratio * E_ref
    n_trials = 2 if opts.two_trial else 1
    n_runs = n_trials + int(opts.check_start)  # the start check: one more trial
    trials: list[dict[str, Any]] = []
    counter = {"it": 0, "elapsed0": 0.0}

    start_trial = 0
    x_start = None
    if rec.state is not None:
        st = rec.state
        counter["it"] = int(st["iteration"])
        counter["elapsed0"] = float(st["elapsed"])
        start_trial = int(st["trial"])
        x_start = np.asarray(st["x"], dtype=float)
        trials = json.loads(str(st["trials"]))
        counter["on_disk"] = counter["it"]
        if "profiled_mu" in st:  # the profiled mode's damping and inner-fit start
            counter["profiled_mu"] = float(st["profiled_mu"])
            counter["profiled_y"] = np.asarray(st["profiled_y"], dtype=float)
        if opts.mode == "profiled":
            log.info("resuming at iteration %d (trial %d): the profiled iteration goes on "
                     "from the checkpoint's E", counter["it"], start_trial + 1)
        elif elog.seek_trial(start_trial):  # exact: replay the trial from its start
            log.info("resuming at iteration %d (trial %d): replaying the trial from its start "
                     "with its %d recorded events", counter["it"], start_trial + 1,
                     len(elog.events) - elog.pos)
        else:
            log.warning("resuming at iteration %d (trial %d) without a record of the trial's "
                        "evaluations: L-BFGS-B restarts at the checkpoint with an empty "
                        "memory (not an exact resume)", counter["it"], start_trial + 1)

    x = None
    reason = "not started"
    prof = None
    main: dict[str, Any] = {}  # the last trial before the start check: x, reason, model
    for trial in range(start_trial, n_runs):
        t_trial = time.perf_counter()
        ev = elog.peek("trial")
        if ev is not None and ev["trial"] != trial:
            elog.diverge(f"the log starts trial {ev['trial'] + 1}, the run trial {trial + 1}")
            ev = None
        if ev is not None:  # exact resume: the trial's recorded start
            counter["it"] = int(ev["it0"])
            x = ev["x"].copy()
            elog.advance()
        elif x_start is not None and trial == start_trial:
            x = x_start
        elif trial == 0 and x0 is not None:
            x = np.asarray(x0, dtype=float).copy()
            if x.shape != (rf.size,):
                raise SceneError(f"estimate: x0 has shape {x.shape}, expected ({rf.size},) "
                                 f"(layout: {rf.layout(with_node_ids=False)})")
        elif trial == n_trials:  # the start check, from the other side of the answer
            x = _mirrored_start(rf, trials, E_min)
        else:
            E_init = None if trial == 0 else x[rf.E_slice]
            theta = None if trial == 0 else x[rf.theta_slice]
            # (the profiled mode fits the forces itself at every E)
            f0 = (initial_forces(rf, E_init, theta)
                  if opts.initial_forces == "dirichlet" and opts.mode != "profiled"
                  else np.zeros(rf.n_F))
            E0 = rf.initial_controls()[rf.E_slice] if E_init is None else E_init
            x = rf.join(E0, f0, theta=theta)
        if ev is None:
            elog.put("trial", {"x": x}, trial=trial, it0=counter["it"])
        # (a resumed trial counts from its first record: its initial point's iteration)
        it_trial0 = min((r["iteration"] for r in rec.records if r["trial"] == trial + 1),
                        default=counter["it"])
        # the trial's own start (a resumed trial: its first record, not the checkpoint)
        start_E = next((r["E"] for r in rec.records if r["trial"] == trial + 1),
                       _E_dict(rf, x))
        if trial == n_trials:  # the check has its own iteration budget
            run_opts = dataclasses.replace(opts, max_iterations=counter["it"] + opts.max_iterations)
        else:
            run_opts = opts
        x, reason, prof = _one_trial(rf, run_opts, x, trial, rec, counter, t_start, E_min,
                                     trials, on_iteration, elog)
        if trial == n_trials - 1:
            main = {"x": x, "reason": reason, "prof": prof}
        trials.append({"trial": trial + 1, "start_E": start_E, "phi": rf(x),
                       **({"x": x.tolist()} if opts.check_start and trial == n_trials - 1
                          else {}),
                       **({"start_check": True} if trial == n_trials else {}),
                       "E": _E_dict(rf, x), "iterations":
                       counter["it"] - it_trial0, "reason": reason,
                       # the steps tried (each a "valley" record; one Φ did not reward
                       # is followed by a "valley undone" record)
                       "valley_steps": sum(1 for r in rec.records if r["trial"] == trial + 1
                                           and r["block"] == "valley"),
                       "seconds": time.perf_counter() - t_trial})
    start_spread = None
    if opts.check_start and len(trials) == n_runs:
        x, reason, prof, start_spread = _checked(rf, opts, trials[n_trials - 1],
                                                 trials[n_trials], main, x, reason, prof)
    ev = rf.evaluate(x)
    E_all, _ = rf.split(x)
    E = {s.name: float(e) for s, e in zip(rf.fp.scene.subdomains, E_all)}
    lnE_std = parameter_std = correlations = E_ratio_std = sigma = None
    no_sigma = []
    if prof is not None:
        sigma = _result_sigma(prof, ev, opts, rf)
        if sigma is None:
            no_sigma.append(f"no standard deviations: {prof.n_parameters} fitted parameters "
                            f"against {ev.n_vertices} residuals leave no noise estimate (give "
                            "the targets' noise level, EstimateOptions(noise=...))")
    if sigma is not None:
        lnE_std = {name: float(v) for name, v in zip(rf.E_names, prof.std(sigma))}
        E_ratio_std = {name: float(x[rf.E_slice][k] / rf.fp.scene.reference.E * lnE_std[name])
                       for k, name in enumerate(rf.E_names)}
        if rf.n_theta:
            parameter_std = {name: float(v)
                             for name, v in zip(rf.theta_names, prof.theta_std(sigma))}
    if prof is not None:
        labels = [f"ln E[{n}]" for n in rf.E_names] + rf.theta_names
        C = prof.correlation
        correlations = {f"{labels[i]} ~ {labels[j]}": float(C[i, j])
                        for i in range(len(labels)) for j in range(i + 1, len(labels))
                        if abs(C[i, j]) > CORRELATION_LIMIT}
    warnings = trust_warnings(rf, x, reason, ev.rms, E_min, lnE_std,
                              parameter_bounds=opts.parameter_bounds, correlations=correlations)
    warnings += no_sigma
    if prof is not None and lnE_std is not None:
        warnings += valley_warnings(rf, prof, lnE_std, opts.lnE_step_tol)
    warnings += fit_warnings(rf, prof, ev.phi, sigma, opts.lnE_step_tol)
    if start_spread is not None:
        warnings += start_warnings(rf, start_spread, lnE_std, opts.lnE_step_tol, sigma)
    check = None
    if opts.basis_check:
        check = basis_check(rf, x, opts, lnE_std)
        warnings += basis_warnings(check)
        rf.evaluate(x)  # the answer's state again (the check moved E and the forces)
    for w in warnings:
        log.warning("not trustworthy: %s", w)
    return EstimationResult(
        E=E, E_ratio={k: v / E_ref for k, v in E.items()}, x=x, phi=ev.phi,
        rms_error=ev.rms, iterations=counter["it"], reason=reason, history=rec.records,
        lnE_std=lnE_std, E_ratio_std=E_ratio_std, noise_level=sigma,
        noise_source=None if sigma is None else (
            (opts.noise_label or "given") if opts.noise is not None else
            "final RMS" if prof is not None and prof.nodal else
            "denoising fits" if denoising_noise(rf) is not None else "estimated"),
        warnings=warnings, parameters=rf.parameters_of(x),
        parameter_std=parameter_std, correlations=correlations,
        timings={"total_s": counter["elapsed0"] + time.perf_counter() - t_start,
                 **rf.fp.stats.as_dict(), "forward_solves": rf.n_forward,
                 "uncertainty_s": float(counter.get("uncertainty_s", 0.0)),
                 "adjoint_solves": rf.n_adjoint},
        trials=[{k: v for k, v in t.items() if k != "x"} for t in trials], basis_check=check)


def _mirrored_start(rf: ReducedFunctional, trials: list[dict[str, Any]], E_min: float
                    ) -> np.ndarray:
    """The start check's start: each free E of the last trial's answer E₁, reflected about
    it in ln E from that trial's first start E₀ — E₁²/E₀, at least a factor 2 from E₁ (on
    the side away from E₀; above E₁ if E₀ was E₁) and not below E_min — with zero forces
    and the answer's parameter controls (the forces: fitted by the profiled mode itself;
    the other modes start from zero forces). Not collective."""
    first, last = trials[0], trials[-1]
    E = []
    for name in rf.E_names:
        e1, e0 = float(last["E"][name]), float(first["start_E"][name])
        d = math.log(e1 / e0)
        step = max(abs(d), math.log(2.0)) * (1.0 if d >= 0 else -1.0)
        E.append(max(e1 * math.exp(step), E_min))
    x_last = np.asarray(last["x"], dtype=float)
    return rf.join(np.array(E), np.zeros(rf.n_F), theta=x_last[rf.theta_slice])


def _checked(rf: ReducedFunctional, opts: EstimateOptions, first: dict[str, Any],
             check: dict[str, Any], main: dict[str, Any], x: np.ndarray, reason: str,
             prof: ProfiledLnE | None
             ) -> tuple[np.ndarray, str, ProfiledLnE | None, dict[str, Any]]:
    """The answer of the run and its start check with the lower Φ (x, its stop reason and
    model), and what the two were (their starts, E and Φ) for :func:`start_warnings`.
    ``main`` holds the first's x, reason and model when this process ran it (else, after a
    resume into the check, its model is made anew). Collective."""
    spread = {"runs": [{k: r[k] for k in ("start_E", "E", "phi")} for r in (first, check)]}
    if check["phi"] <= first["phi"]:
        spread["reported"] = 2
        return x, reason, prof, spread
    spread["reported"] = 1
    x1 = np.asarray(first["x"], dtype=float)
    if main and np.array_equal(main["x"], x1):
        return main["x"], main["reason"], main["prof"], spread
    from . import profiled  # a resume into the check: the first's model made anew
    basis = (rf.polynomial_force_basis(opts.force_degree) if opts.force_basis == "polynomial"
             else rf.laplace_beltrami_force_basis(opts.force_modes))
    return x1, first["reason"], profiled.model_at(rf, opts, x1, basis), spread


#: the start check's other answer is ruled out when it fits worse by this much:
#: 2 (Φ_other − Φ) / σ² above it (a likelihood ratio of about 95 % for one parameter)
START_LIKELIHOOD_RATIO = 4.0


def start_warnings(rf: ReducedFunctional, spread: dict[str, Any],
                   lnE_std: dict[str, float] | None, tol: float,
                   sigma: float | None = None) -> list[str]:
    """An E that two starts left more than a standard deviation (and 100 ``tol``) apart,
    both fitting the targets about as well: 2 ΔΦ / σ² below
    :data:`START_LIKELIHOOD_RATIO` for the noise level σ (no σ: any ΔΦ). Then the misfit
    has several minima in E that the data do not tell apart, or the stopping rule called a
    valley converged. An answer that fits decisively worse is a minimum the other start
    escaped (logged, not a warning: measured on Table 1's case 150 in the profiled mode,
    from 75: E 138.4 at Φ 2.2e-3 against 149.98 at 4.5e-10). Not collective."""
    (a, b) = spread["runs"]
    dphi = abs(a["phi"] - b["phi"])
    if sigma is not None and sigma > 0 and 2.0 * dphi / sigma**2 > START_LIKELIHOOD_RATIO:
        worse = a if a["phi"] > b["phi"] else b
        log.info("start check: the run from %s ended at E %s with phi %.6e, worse by "
                 "2 dphi / sigma^2 = %.3g: ruled out", worse["start_E"], worse["E"],
                 worse["phi"], 2.0 * dphi / sigma**2)
        return []
    out = []
    for name in rf.E_names:
        d = abs(math.log(a["E"][name] / b["E"][name]))
        std = (lnE_std or {}).get(name, 0.0)
        if d > max(std, 100.0 * tol):
            out.append(
                f"E[{name}] depends on the start: from {a['start_E'][name]:.4g} it ended at "
                f"{a['E'][name]:.6g} (phi {a['phi']:.6e}), from {b['start_E'][name]:.4g} at "
                f"{b['E'][name]:.6g} (phi {b['phi']:.6e}), "
                + (f"{d / std:.2g} standard deviations apart" if std > 0 else
                   f"{100 * d:.2g} % apart")
                + f": the misfit has several minima in E, or a flat valley (the lower phi, "
                f"run {spread['reported']}, is reported)")
    return out


#: the profiled mode's inner force fit is ambiguous at the answer when a refit ends this
#: far from the run's own: 2 |ΔΦ| / σ² above it, i.e. the ln E interval over which the
#: profiled misfit rises by |ΔΦ| is wider than ± 2 standard deviations
FIT_AMBIGUITY = 4.0


def fit_warnings(rf: ReducedFunctional, prof: ProfiledLnE | None, phi: float,
                 sigma: float | None, tol: float) -> list[str]:
    """The profiled mode's answer when its inner force fit is ambiguous. Refitted at the
    answer's E from zero and from perturbed coefficients, the fit ends at a misfit
    (:attr:`ProfiledLnE.refit_phi`, the farthest of those that fit at least half as well)
    |ΔΦ| from the run's warm-started one: which local minimum the path carried decides the
    profiled misfit by |ΔΦ|, so ln E is determined only to about δ = √(2 |ΔΦ| (H⁻¹)_jj),
    the half-width over which the profiled misfit rises by |ΔΦ|. Warned when
    2 |ΔΦ| / σ² > :data:`FIT_AMBIGUITY` (δ above two standard deviations) and
    δ > 100 ``tol`` (0.1 % by default: on exact targets the stds are tiny and a fit's last
    digits would count). Measured: on the layered box with noisy open targets the same
    seed ended up to 0.78 apart in ln E from E 10 and 60 with stds of 0.07–0.14, profiled Φ
    scanned over E differs by up to 26 σ² between the fits' branches, and all 16 seeds are
    flagged (2|ΔΦ|/σ² 6–69 on 0.5.2 and 0.11); on noisy closed spheres (Table 1's case
    150, σ 1 % of the radius, denoised) the starts 200 and 75 end up to 5 stds apart, all
    flagged; Table 1's and the box's exact cases pass (δ ≤ 4.1e-5). Not collective."""
    if prof is None or prof.refit_phi is None or not sigma:
        return []
    dphi = abs(prof.refit_phi - phi)
    ratio = 2.0 * dphi / sigma**2
    if ratio <= FIT_AMBIGUITY:
        return []
    out = []
    for name, ic in zip(rf.E_names, prof.inverse_curvature):
        delta = math.sqrt(2.0 * dphi * max(float(ic), 0.0))  # = √ratio standard deviations
        if delta > 100.0 * tol:
            out.append(
                f"E[{name}] is not determined to its standard deviation: the force fit at the "
                f"answer is ambiguous (refitted from other coefficients it ends at phi "
                f"{prof.refit_phi:.6e} against the run's {phi:.6e}, 2 dphi / sigma^2 = "
                f"{ratio:.3g}), so the profiled misfit depends on the fit's path and ln E "
                f"only to about {delta:.2g} ({math.sqrt(ratio):.2g} standard deviations); "
                "use mode = 'joint', which fits E and the forces together")
    return out


#: L-BFGS-B iterations of the force fit after a valley step (:func:`_valley_point`)
VALLEY_FIT_ITERATIONS = 20

#: a relative standard deviation of E above this calls E practically unidentifiable
UNIDENTIFIABLE_STD = 0.5
#: an E below this many times its lower bound (E_min_ratio × E_ref) was run down to the
#: bound, not determined (measured on the curved tube under bending, LB 25, noisy, from
#: 33.3: E 1.55e-5 against the bound 1e-5, reported trusted with a std of 1.5e-7)
NEAR_BOUND = 10.0
#: E / E_ref beyond this (or below its inverse) is not a material the data determined
E_RATIO_LIMIT = 1e6
#: two material controls correlated beyond this (forces profiled out): only a combination
#: of them is determined (e.g. E and ν of a uniformly compressed core: its bulk modulus)
CORRELATION_LIMIT = 0.98


def trust_warnings(rf: ReducedFunctional, x: np.ndarray, reason: str, rms: float,
                   E_min: float, lnE_std: dict[str, float] | None = None, *,
                   parameter_bounds: dict[str, tuple[float | None, float | None]] | None = None,
                   correlations: dict[str, float] | None = None) -> list[str]:
    """Why an estimate at ``x`` is not to be trusted, each with the number that shows it:
    it did not converge; an E sits at (or within ``NEAR_BOUND`` of) its lower bound or
    beyond ``E_RATIO_LIMIT`` from the
    reference; the final RMS surface distance exceeds the moving surfaces' mean edge length
    (the targets were not reached: wrong units, a wrong or swapped target, a load the
    forces cannot produce); an E has a relative standard deviation above
    ``UNIDENTIFIABLE_STD``; a parameter control sits at one of its ``parameter_bounds``;
    two material controls are correlated beyond ``CORRELATION_LIMIT`` (``correlations``).
    Collective (the same list on every rank)."""
    out: list[str] = []
    if reason != "converged":
        out.append(f"the optimizer stopped on {reason!r}, not on the convergence test")
    E_ref = rf.fp.scene.reference.E
    for name, e in zip(rf.E_names, x[rf.E_slice]):
        if e <= E_min * (1 + 1e-6):
            out.append(f"E[{name}] = {e:.6g} is at its lower bound ({E_min:.3g} = "
                       f"E_min_ratio × E_ref)")
        elif e <= NEAR_BOUND * E_min:
            out.append(f"E[{name}] = {e:.6g} is within a factor {NEAR_BOUND:g} of its lower "
                       f"bound ({E_min:.3g} = E_min_ratio × E_ref): the optimizer ran it down "
                       "to where the bound stops it, the data did not determine it")
        elif not (1 / E_RATIO_LIMIT < e / E_ref < E_RATIO_LIMIT):
            out.append(f"E[{name}] / E_ref = {e / E_ref:.3g} is beyond {E_RATIO_LIMIT:g}: "
                       "the data do not determine it")
    for (pname, _), label, v in zip(rf.theta, rf.theta_names, x[rf.theta_slice]):
        for side, b in zip(("lower", "upper"), (parameter_bounds or {}).get(pname, (None, None))):
            if b is not None and abs(v - b) <= 1e-6 * max(abs(b), 1e-3):
                out.append(f"{label} = {v:.6g} is at its {side} bound {b:g} (parameter_bounds)")
    for pair, c in (correlations or {}).items():
        out.append(f"{pair} are correlated {c:+.3f} (forces profiled out): the data determine "
                   "a combination of them, not each (fix one, or add data that separates "
                   "them)")
    h = _mean_edge(rf)
    if rms > h:
        out.append(f"the final RMS surface distance {rms:.4g} exceeds the moving surfaces' "
                   f"mean edge length {h:.4g}: the targets were not reached (wrong units or "
                   "target, or a load the forces cannot produce?)")
    for name, std in (lnE_std or {}).items():
        if std > UNIDENTIFIABLE_STD:
            out.append(f"E[{name}] is practically unidentifiable: relative standard deviation "
                       f"{100 * std:.3g} % (> {100 * UNIDENTIFIABLE_STD:g} %)")
    return out


def _in_valley(step: np.ndarray, std: np.ndarray, tol: float) -> np.ndarray:
    """Which profiled ln E steps are still significant: above 100 ``tol`` (0.1 % of E by
    default: negligible whatever the std, which on exact targets is tiny and would count any
    leftover) and a tenth of their standard deviation."""
    return np.abs(step) > np.maximum(100.0 * tol, 0.1 * np.asarray(std))


def denoising_noise(rf: ReducedFunctional) -> float | None:
    """The noise level the denoising fits of the targets estimated (each
    :attr:`TargetSurface.noise`), the RMS over the moving vertices, when every moving
    surface's target carries one; else None. Not collective (the targets are the same on
    every rank)."""
    levels, counts = [], []
    for name, nodes in rf.fp.surfaces.items():
        level = getattr(rf.targets[name], "noise", None)
        if level is None:
            return None
        levels.append(float(level))
        counts.append(nodes.size)
    if not levels:
        return None
    return float(np.sqrt(np.average(np.square(levels), weights=counts)))


def _result_sigma(prof: ProfiledLnE, ev: Any, opts: EstimateOptions,
                  rf: ReducedFunctional | None = None) -> float | None:
    """The residual standard deviation a result's standard deviations use at the evaluation
    ``ev``: the nodal model's own, the given noise level, the denoising fits' estimate of
    the targets' noise (:func:`denoising_noise`), or the residuals' estimate; None where the
    residuals are too few for one (a force basis without ``opts.noise``)."""
    if prof.nodal:
        return prof.sigma
    if opts.noise is None and rf is not None:
        fits = denoising_noise(rf)
        if fits is not None:
            return fits
    if opts.noise is not None or ev.n_vertices > prof.n_parameters:
        return prof.noise_level(ev.phi, ev.n_vertices, opts.noise)
    return None


def _valley_point(rf: ReducedFunctional, x: np.ndarray, prof: ProfiledLnE | None,
                  opts: EstimateOptions, E_min: float, dtns: _DtNAtCurrent | None = None
                  ) -> np.ndarray:
    """x with ln E moved by its profiled Gauss–Newton step (capped at |δ ln E| ≤ 0.5) and
    the force-node displacements w held, for the forces to be fitted anew: f + D(E') w −
    D(E) w, D the Dirichlet-to-Neumann map (the alternation's maps at the current E,
    ``dtns``, as its held-displacement E block makes them; else two maps made and dropped
    here, the joint mode's own map being a fixed parametrization); x itself when no step is
    significant (:func:`_in_valley`; no standard deviation to judge it by: x too). The
    step's own force-node response δw (the ridge pattern −Σ_k y_k δp_k of the profiled
    model; tried) is not taken: with nodal forces it is a large tangential pattern, and
    the closest-point residual's curvature makes Φ rise along it (measured on Table 1's
    case 400 from zero forces: Φ 2.6e-5 → 7.9e-4 at the full step, 5.7e-5 at a quarter).
    Collective."""
    sigma = None if prof is None else _result_sigma(prof, rf.evaluate(x), opts, rf)
    if sigma is None or not np.any(_in_valley(prof.step, prof.std(sigma), opts.lnE_step_tol)):
        return x.copy()
    alpha = min(1.0, 0.5 / float(np.max(np.abs(prof.step))))
    xn = x.copy()
    xn[rf.E_slice] = np.maximum(x[rf.E_slice] * np.exp(alpha * prof.step), E_min)
    own = None
    if dtns is None:  # maps of this step only, starting at x's E
        rf.fp.set_E(rf.split(x)[0])
        dtns = own = _DtNAtCurrent(rf, _RememberingDtN(rf.fp.dirichlet_to_neumann()))
    try:
        return _HeldDisplacements(rf, dtns, x).controls(xn)
    finally:
        if own is not None:
            own.destroy()


def valley_warnings(rf: ReducedFunctional, prof: ProfiledLnE, lnE_std: dict[str, float],
                    tol: float) -> list[str]:
    """An E whose profiled Gauss–Newton step (the forces following: a force basis's joint
    model, or nodal forces under their prior, :meth:`ReducedFunctional.profiled_nodal`) is
    still above 100 ``tol`` and a tenth of its standard deviation sits in a valley where E and
    the forces trade off: the F-fixed stopping rule called it converged, but E would still
    move. Not collective (the same inputs on every rank)."""
    out = []
    for name, step in zip(rf.E_names, prof.step):
        std = lnE_std[name]
        if _in_valley(np.array([step]), np.array([std]), tol)[0]:
            what, fix = (("the nodal forces", "a smooth force basis, force_basis="
                          "'laplace-beltrami' or 'polynomial', determines E better")
                         if prof.nodal else
                         ("the force-basis coefficients", "a smaller lnE_step_tol or "
                          "noise_fraction lets it go on"))
            out.append(f"E[{name}] sits in a valley where E and {what} trade off: with the "
                       f"forces following, ln E would still move by {step:+.3g} "
                       f"({abs(step) / max(std, 1e-300):.2g} standard deviations); the result "
                       f"depends on where the optimizer stopped ({fix})")
    if not prof.converged:
        out.append(f"the profiled curvature of ln E did not converge in {prof.iterations} "
                   "CGLS iterations: the standard deviations are lower bounds")
    return out


def _mean_edge(rf: ReducedFunctional) -> float:
    """Mean edge length of the moving surfaces' triangles. Collective."""
    total, count = 0.0, 0
    for name, nodes in rf.fp.surfaces.items():
        T = rf.fp.surface_triangles(name)
        X = nodes.coords
        for a, b in ((0, 1), (1, 2), (2, 0)):
            total += float(np.linalg.norm(X[T[:, a]] - X[T[:, b]], axis=1).sum())
            count += len(T)
    return total / max(count, 1)


def _E_dict(rf: ReducedFunctional, x: np.ndarray) -> dict[str, float]:
    E_all, _ = rf.split(x)
    return {s.name: float(e) for s, e in zip(rf.fp.scene.subdomains, E_all)}


def _converged(rf: ReducedFunctional, opts: EstimateOptions, x: np.ndarray, g: np.ndarray,
               dtn: DirichletToNeumann | None, s_f: float, s_len: float,
               basis: np.ndarray | None = None, s_theta: np.ndarray | None = None,
               h_c: np.ndarray | None = None, held: bool = False,
               profile: Callable[[np.ndarray], ProfiledLnE] | None = None) -> bool:
    """The stopping rule (see the module docstring). ``h_c``: Gauss–Newton curvatures of the
    rigid coefficients c (:func:`_rigid_curvatures`). ``held``: judge ln E by its step with
    the force-node displacements held (:func:`_held_gradient`; ``dtn`` at x's E) instead of
    the forces (the alternation that holds displacements); ``profile``: by its step with the
    forces in their basis profiled out (the joint Gauss–Newton step, m + n_E + n_c
    re-solves: with a basis the force nodes cannot be held, and the held step stays
    nonzero at the optimum)."""
    gE, gF = g[rf.E_slice], g[rf.F_slice]
    f = x[rf.F_slice]
    sigma = rf.rms(x)  # σ̂ of the noise floors below
    f_floor = 0.0
    if opts.stopping == "scaled" and dtn is not None:
        # displacement-parametrized forces: the step they would still move their nodes by
        gw = dtn.apply(gF) if rf.n_F else gF
        if basis is not None and rf.n_F:
            gw = basis @ (basis.T @ gw)
        # noise floor: the RMS residual σ̂ over the moving vertices sets how well a node
        # displacement is determined (σ̂ per free component, spread over the nodes by a basis)
        n_free = basis.shape[1] if basis is not None else rf.n_F
        f_floor = opts.noise_fraction * sigma * math.sqrt(n_free / max(rf.n_F, 1))
        f_step, f_tol = float(np.sqrt(np.mean(gw**2))), max(opts.f_step_tol * s_f, f_floor)
        f_ok = rf.n_F == 0 or f_step < f_tol
        log.debug("stopping: force step %.3e (tolerance %.3e)", f_step, f_tol)
    else:
        f_ok = rf.n_F == 0 or np.linalg.norm(gF) < opts.f_gradient_tol * np.linalg.norm(f)
    if opts.stopping == "scaled" and rf.n_c:  # rigid coefficients: their Gauss–Newton step
        h = _rigid_curvatures(rf, x) if h_c is None else h_c
        f_ok = f_ok and bool(np.max(np.abs(g[rf.c_slice]) / h) < opts.f_step_tol * s_len)
    if not f_ok:
        return False
    if rf.n_theta:  # parameter controls: their Gauss–Newton step relative to their scale
        s_t = np.ones(rf.n_theta) if s_theta is None else s_theta
        # steps in the scaled variables (τ for ν, θ / s for the rest)
        steps_t = rf.parameter_gauss_newton_steps(x, np.array(
            [float(_dtheta_dz(n, v, s)) for (n, _), v, s in zip(rf.theta, x[rf.theta_slice], s_t)]))
        gt = g[rf.theta_slice]
        for k, ((name, _), v) in enumerate(zip(rf.theta, x[rf.theta_slice])):
            lo, hi = opts.parameter_bounds.get(name, (None, None))
            tol_b = 1e-6 * max(abs(v), 1e-3)
            if (lo is not None and v - lo <= tol_b and gt[k] > 0) or \
                    (hi is not None and hi - v <= tol_b and gt[k] < 0):
                steps_t[k] = 0.0  # held by its bound (a trust warning says so)
        if not np.all(steps_t < opts.lnE_step_tol):
            return False
    if rf.n_E == 0:
        return True
    if opts.stopping == "paper":
        return bool(np.linalg.norm(gE) < opts.e_gradient_tol * np.linalg.norm(x[rf.E_slice]))
    if profile is not None:
        prof = profile(x)
        steps = np.abs(prof.step)
        curv = 1.0 / np.maximum(prof.inverse_curvature, 1e-300)
    elif held and dtn is not None:
        _, steps, curv = _held_gradient(rf, dtn.dtn, x, g, steps=True)
    else:
        steps, curv = rf.lnE_gauss_newton_steps(x, with_curvature=True)
    log.debug("stopping: ln E steps %s (tolerance %.1e)", steps, opts.lnE_step_tol)
    # noise floor: σ̂/√curvature is (a lower bound of) the standard deviation of ln E that the
    # residuals leave; a step far below it changes nothing that the data can tell
    floor = opts.noise_fraction * sigma / np.sqrt(np.maximum(curv, 1e-300))
    return bool(np.all(steps < np.maximum(opts.lnE_step_tol, floor)))


def _normal_jacobians(rf: ReducedFunctional, x: np.ndarray) -> dict[str, np.ndarray]:
    """n nᵀ per owned moving vertex, n the unit vertex normal of the deformed moving surface
    at x: the Gauss–Newton model of a distance residual for the stopping rule's scales.
    Made so because the closest target triangle's normal, which ``residual_jacobian`` once
    took, is a tie at a vertex lying on a target vertex or edge — every force node after
    the Dirichlet start, every vertex at a same-mesh optimum — that the last bits of the
    solve decided. ``residual_jacobian`` is tie-free now too (d/|d|, and on the target the
    target's interpolated vertex normals); the scales keep the moving surface's normals,
    which the documented iteration counts were measured with. Collective."""
    fp = rf.fp
    ev = rf.evaluate(x)
    out = {}
    for name, nodes in fp.surfaces.items():
        P = nodes.coords + fp.surface_displacement(ev.u, name)
        n = vertex_normals(P, fp.surface_triangles(name))[nodes.positions]
        out[name] = n[:, :, None] * n[:, None, :]
    return out


def _rigid_curvatures(rf: ReducedFunctional, x: np.ndarray) -> np.ndarray:
    """Gauss–Newton curvature Σ_v |(n nᵀ) r_k(v)|² of each rigid coefficient c_k at x
    (:func:`_normal_jacobians`; no solve: the modes' vertex values; N/3 per translation on a
    sphere). Collective."""
    fp = rf.fp
    jac = _normal_jacobians(rf, x)
    h = np.zeros(rf.n_c)
    for k, mode in enumerate(rf._R):
        marr = fp.vertex_values(mode).reshape(-1, 3)
        for name, nodes in fp.surfaces.items():
            r = np.einsum("nij,nj->ni", jac[name], marr[nodes.blocks])
            h[k] += float(np.sum(r * r))
    h = fp.comm.allreduce(h, op=MPI.SUM)
    return np.maximum(h, 1e-300)


def _scene_length(rf: ReducedFunctional) -> float:
    """Bounding-box diagonal of the moving surfaces (not collective: global coordinates)."""
    X = np.concatenate([nodes.coords for nodes in rf.fp.surfaces.values()])
    return float(np.linalg.norm(X.max(axis=0) - X.min(axis=0)))


def _one_trial(rf: ReducedFunctional, opts: EstimateOptions, x: np.ndarray, trial: int,
               rec: _Recorder, counter: dict[str, Any], t_start: float, E_min: float,
               trials: list[dict[str, Any]],
               on_iteration: Callable[[dict[str, Any]], None] | None,
               elog: _EvalLog | None = None
               ) -> tuple[np.ndarray, str, ProfiledLnE | None]:
    elog = elog or _EvalLog(None, rf.fp.comm, False)
    scaled = opts.variables == "scaled"
    x_rest = x.copy()
    x_rest[rf.F_slice] = 0.0
    x_rest[rf.c_slice] = 0.0
    # lengths on the scale of the initial surface distance (targets on the moving surfaces:
    # 1e-3 of the scene's size)
    s_len = rf.rms(x_rest) or 1e-3 * _scene_length(rf)
    f = x[rf.F_slice]
    dtn = dtns = None
    if (scaled and rf.n_F and opts.force_variables == "displacement"
            and opts.mode != "profiled"):
        E_x, _ = rf.split(x)
        rf.fp.set_E(E_x)
        dtn = _RememberingDtN(rf.fp.dirichlet_to_neumann())
        dtns = _DtNAtCurrent(rf, dtn)
        w = dtn.displacement_of(f)
        s_f = float(np.sqrt(np.mean(w**2))) if np.any(w) else s_len
    else:
        # raw forces: their RMS, or the force E_ref s_len h that moves a node by s_len
        s_f = (float(np.sqrt(np.mean(f**2))) if rf.n_F and np.any(f)
               else rf.fp.scene.reference.E * s_len * _mean_edge(rf))
    # the alternation's E block holds the force-node displacements (its F block then works
    # with the map at the current E)
    held_mode = opts.mode == "alternating" and dtns is not None and opts.hold == "displacement"

    def current_dtn() -> _RememberingDtN | None:
        return dtns.cur if dtns is not None else None

    basis = None
    profile = None
    if dtn is not None and opts.force_basis != "nodal":
        basis = (rf.polynomial_force_basis(opts.force_degree) if opts.force_basis == "polynomial"
                 else rf.laplace_beltrami_force_basis(opts.force_modes))
        x = x.copy()  # start from the initial forces' part in the basis
        x[rf.F_slice] = dtn.apply(basis @ (basis.T @ w))
        directions: dict[str, Any] = {}  # the basis as nodal forces S B, and the map S

        def basis_forces(dmap: _RememberingDtN) -> np.ndarray:
            """S B for the map S (kept while S is the same map: m solves each)."""
            if directions.get("map") is not dmap:
                directions.update(map=dmap, SB=np.stack([dmap.apply(b) for b in basis.T],
                                                        axis=1))
            return directions["SB"]

        def profile(xk: np.ndarray) -> ProfiledLnE:
            # holding displacements the F block's span is S(E) B at the current E; else the
            # span of the first map asked
            return rf.profiled_lnE(xk, basis_forces(dtns.at(xk) if held_mode else
                                                    directions.get("map", current_dtn())))
    # a translation moves all surface vertices: scale each rigid coefficient so its
    # Gauss–Newton curvature matches that of one force-node displacement component
    h_c = _rigid_curvatures(rf, x) if rf.n_c else np.ones(0)
    s_c = (s_f if dtn is not None else s_len) / np.sqrt(h_c)
    # the objective in units of its value at rest (½ N s_len²): L-BFGS-B's first step and
    # line search then do not depend on the length unit
    n_v = sum(nodes.size for nodes in rf.fp.surfaces.values())
    s_phi = 0.5 * n_v * s_len**2
    # parameter controls in units of their starting values (1 where that is 0)
    t0 = np.abs(x[rf.theta_slice])
    s_theta = np.where(t0 > 0, t0, 1.0)
    # an exact resume replays with the recorded scales (recomputed: they should agree)
    ev = elog.peek("scales")
    if ev is not None:
        now = [s_len, s_f, s_phi, *np.atleast_1d(s_c), *s_theta, *np.atleast_1d(h_c)]
        was = [ev["s_len"], ev["s_f"], ev["s_phi"], *ev["s_c"], *ev["s_theta"], *ev["h_c"]]
        if len(now) != len(was) or not _same_point(np.array(now, float), np.array(was)):
            log.warning("exact resume: the trial's scales recomputed differ from the recorded "
                        "ones (%s vs %s); replaying with the recorded ones", now, was)
        s_len, s_f, s_phi = ev["s_len"], ev["s_f"], ev["s_phi"]
        s_c, s_theta, h_c = ev["s_c"].copy(), ev["s_theta"].copy(), ev["h_c"].copy()
        elog.advance()
    else:
        elog.put("scales", {"s_c": np.atleast_1d(s_c), "s_theta": s_theta,
                            "h_c": np.atleast_1d(h_c)},
                 s_len=float(s_len), s_f=float(s_f), s_phi=float(s_phi))
    if opts.mode == "joint":
        blocks = ["EF"]
    else:
        # holding displacements, E first: the initial forces put the force nodes on their
        # targets, and E for that boundary motion is the most the data say (an F block first
        # would slide them to absorb the initial E's misfit); the paper's order otherwise
        blocks = [b for b in (("E", "F") if held_mode and basis is None else ("F", "E"))
                  if (b == "F" and rf.n_F) or (b == "E" and (rf.n_E or rf.n_theta))]

    comm = rf.fp.comm
    on_disk = counter.get("on_disk", -1)  # the iterations a resumed run has recorded

    def record(xk: np.ndarray, block: str, advance: bool = True) -> None:
        counter["it"] += int(advance)
        if advance and counter["it"] <= on_disk:
            return  # replayed: its record is in the history already
        phi, g = rf.value_and_gradient(xk)
        E = _E_dict(rf, xk)
        E_ref = rf.fp.scene.reference.E
        r = {"iteration": counter["it"], "trial": trial + 1, "block": block, "phi": phi,
             "grad_E_norm": float(np.linalg.norm(g[rf.E_slice])),
             "grad_F_norm": float(np.linalg.norm(g[rf.F_slice])),
             "F_norm": float(np.linalg.norm(xk[rf.F_slice])),
             "E": E, "E_ratio": {k: v / E_ref for k, v in E.items()},
             **({"parameters": rf.parameters_of(xk)} if rf.n_theta else {}),
             "rms_error": rf.rms(xk),  # wall time of rank 0, the same on every rank:
             "wall_s": comm.bcast(counter["elapsed0"] + time.perf_counter() - t_start, root=0)}
        rec.add(r, xk, {"trial": trial, "elapsed": r["wall_s"],
                        "trials": json.dumps(trials),
                        **{k: counter[k] for k in ("profiled_mu", "profiled_y")
                           if k in counter}})
        log.info("it %4d %s  phi %.6e  rms %.3e  |dE| %.2e  |dF| %.2e  E %s", r["iteration"],
                 block, phi, r["rms_error"], r["grad_E_norm"], r["grad_F_norm"],
                 ", ".join(f"{k}={v:.6g}" for k, v in E.items()))
        if on_iteration is not None:
            on_iteration(r)

    if opts.mode == "profiled":  # variable projection (femreg_fenicsx.profiled)
        from . import profiled
        basis = (rf.polynomial_force_basis(opts.force_degree) if opts.force_basis == "polynomial"
                 else rf.laplace_beltrami_force_basis(opts.force_modes))
        first = not (rec.records and rec.records[-1]["trial"] == trial + 1)
        return profiled.run(rf, opts, x, basis, E_min, counter, record, first)

    def run_block(block: str, x_base: np.ndarray, maxiter: int) -> tuple[np.ndarray, int, str]:
        s_E = None
        held: _HeldDisplacements | _ProfiledResponse | None = None
        if held_mode and block == "E" and rf.n_F:
            # the forces follow E: with nodal forces the force nodes stay put, with a basis
            # the forces move along the joint Gauss–Newton model's response
            held = (_ProfiledResponse(rf, x_base, s_f * basis_forces(dtns.at(x_base)))
                    if basis is not None else _HeldDisplacements(rf, dtns, x_base))
        if held_mode and block == "E" and rf.n_E:
            # ln E in units of √(s_φ / its Gauss–Newton curvature) with the forces following:
            # a curvature of one, so L-BFGS-B's first step of the block (the gradient itself)
            # is the Gauss–Newton step (measured on Table 1 at 0.6: 94 instead of 121
            # iterations on four cases; recorded for an exact resume). No step left to take:
            # the block is done
            def e_scales() -> np.ndarray:
                st, curv = _following_steps(rf, held, dtns, x_base)
                s = np.where(st < opts.lnE_step_tol, 0.0,
                             np.sqrt(s_phi / np.maximum(curv, 1e-300)))
                log.debug("E block: Gauss-Newton steps %s, scales %s", st, s)
                return s

            s_E = elog.recorded("e_scale", "s", e_scales)
            if not np.any(s_E):
                return x_base, 0, "block done"
            s_E = np.where(s_E > 0, s_E, np.max(s_E))
        T_F = None
        if held_mode and block == "F" and basis is not None:
            # the basis coefficients whitened by their Gauss–Newton Hessian at the block's
            # start (m re-solves): L-BFGS-B's first step is then the Gauss–Newton step of the
            # block, where restarted memory otherwise crawls along the directions the
            # targets barely see (sideways on a flat face)
            T_F = elog.recorded("f_scale", "T", lambda: _whitening(
                rf, x_base, s_f * basis_forces(dtns.at(x_base)), s_phi)).reshape(
                    basis.shape[1], basis.shape[1])
        var = _Variables(rf, block, scaled, s_f, s_c,
                         dtns.at(x_base) if held_mode else dtn, basis, s_theta, s_E, T_F)
        state = {"x": x_base.copy(), "n": 0}

        def to_x(z: np.ndarray) -> np.ndarray:
            xz = var.x_of(z, x_base)
            return held.controls(xz) if held is not None else xz

        def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
            z = np.array(z, dtype=float, copy=True)
            ev = elog.peek("eval")
            if ev is not None:  # exact resume: the recorded answer at the recorded point
                same = comm.allreduce(int(_same_point(z, ev["z"])), op=MPI.MIN)
                if same:
                    elog.advance()
                    if ev["failed"]:
                        counter["newton_failures"] = counter.get("newton_failures", 0) + 1
                    else:
                        state["phi_max"] = max(state.get("phi_max", ev["phi"]), ev["phi"])
                        state["grad"] = ev["g"].copy()
                    return ev["phi"], ev["g"].copy()
                elog.diverge(f"L-BFGS-B asks for another point, |dz| = "
                             f"{np.linalg.norm(z - ev['z']) if z.shape == ev['z'].shape else -1:.3e}")
            xz = to_x(z)
            try:
                phi, g = rf.value_and_gradient(xz)
                if isinstance(held, _ProfiledResponse):
                    g = held.gradient(xz, g)
                elif held is not None:
                    g = _held_gradient(rf, dtns.at(xz).dtn, xz, g)
            except NewtonError as err:  # a step too far for a nonlinear law: back off
                counter["newton_failures"] = counter.get("newton_failures", 0) + 1
                if counter["newton_failures"] > 20 or "grad" not in state:
                    raise
                log.warning("a trial step failed (%s): the line search backs off", err)
                phi = 10.0 * state["phi_max"] + 1.0
                elog.put("eval", {"z": z, "g": state["grad"]}, phi=float(phi), failed=True)
                return phi, state["grad"]
            phi = phi / s_phi
            state["phi_max"] = max(state.get("phi_max", phi), phi)
            state["grad"] = var.grad_z(xz, g) / s_phi
            elog.put("eval", {"z": z, "g": state["grad"]}, phi=float(phi), failed=False)
            return phi, state["grad"].copy()

        def callback(zk: np.ndarray, *args: Any) -> None:
            xk = to_x(zk)
            state["x"], state["n"] = xk, state["n"] + 1
            record(xk, block)
            if held_mode and block == "E":
                # the E block ends once E would not move with the force nodes held; whether
                # the run has converged is decided after the forces have answered
                if rf.n_E and elog.replay("decide", lambda: bool(np.all(
                        _following_steps(rf, held, dtns, xk)[0] < opts.lnE_step_tol))):
                    raise _Stop("block converged")
            elif elog.replay("decide", lambda: _converged(
                    rf, opts, xk, rf.gradient(xk), current_dtn(), s_f, s_len, basis, s_theta,
                    h_c, held=held_mode,
                    profile=profile if held_mode and basis is not None else None)):
                raise _Stop("converged")
            if counter["it"] >= opts.max_iterations:
                raise _Stop("max_iterations")

        try:
            res = scipy.optimize.minimize(
                # the block's starting z recorded: it maps the forces through a DtN solve,
                # which on several ranks differs from run to run in its last bits, and
                # L-BFGS-B's iterates (E among them) are bitwise the recorded ones only from
                # the recorded z0 (logs of an older femreg recompute it, as they did)
                fun, elog.recorded("start", "z", lambda: var.z_of(x_base), optional=True),
                jac=True, method="L-BFGS-B",
                bounds=var.bounds(E_min, opts.parameter_bounds),
                callback=callback,
                options={"maxiter": maxiter, "maxcor": opts.maxcor, "ftol": 0.0, "gtol": 0.0,
                         "maxls": 50, "maxfun": 20 * maxiter + 50})
            msg = str(res.message)
            if isinstance(res.message, bytes):
                msg = res.message.decode()
            if "ABNORMAL" in msg.upper():
                msg = "no descent direction"
            elif state["n"] >= maxiter:
                msg = "block done"
            return state["x"], state["n"], msg
        except _Stop as stop:
            return state["x"], state["n"], ("block done" if stop.reason == "block converged"
                                            else stop.reason)

    def _loop() -> tuple[np.ndarray, str]:
        nonlocal x
        if not (rec.records and rec.records[-1]["trial"] == trial + 1):
            record(x, "initial", advance=False)  # the starting point of a trial
        if elog.replay("decide", lambda: _converged(rf, opts, x, rf.gradient(x), current_dtn(),
                                                    s_f, s_len, basis, s_theta, h_c,
                                                    held=held_mode)):
            return x, "converged"
        stalls = 0
        while True:
            for block in blocks:
                remaining = opts.max_iterations - counter["it"]
                if remaining <= 0:
                    return x, "max_iterations"
                maxiter = remaining if opts.mode == "joint" else min(opts.block_iterations, remaining)
                phi_before = elog.replay("value", lambda x=x: rf(x))
                x, n, msg = run_block(block, x, maxiter)
                if msg in ("converged", "max_iterations"):
                    return x, msg
                if opts.mode == "joint":
                    return x, msg
                stalls = stalls + 1 if (n == 0 or elog.replay("value", lambda x=x: rf(x))
                                        >= phi_before) else 0
                if stalls >= len(blocks):
                    return x, "no descent direction"

    def final_model(xk: np.ndarray) -> ProfiledLnE | None:
        """The profiled Gauss–Newton model at the end: the uncertainty of ln E and θ (nodal
        forces: under the force prior of ReducedFunctional.profiled_nodal)."""
        if not (rf.n_E or rf.n_theta):
            return None
        if profile is not None:
            return profile(xk)
        if not rf.n_F:
            return None
        t_prof = time.perf_counter()
        prof = rf.profiled_nodal(xk, opts.noise if opts.noise is not None
                                 else max(rf.rms(xk), 1e-9 * _scene_length(rf)))
        counter["uncertainty_s"] = (counter.get("uncertainty_s", 0.0)
                                    + time.perf_counter() - t_prof)
        log.info("uncertainty (nodal forces profiled out): %d CGLS iterations, %.1f s%s",
                 prof.iterations, time.perf_counter() - t_prof,
                 "" if prof.converged else " (not converged: lower bounds)")
        return prof

    try:
        x, reason = _loop()
        prof = None
        # nodal forces: the stopping rule judged E with the forces (joint) or the force nodes
        # (alternation) held; if the profiled model says E would still move with the forces
        # following (a valley where they trade off), step ln E with the force nodes held,
        # fit the forces anew and go on from there
        valley_ok = dtns is not None and bool(rf.n_F and rf.n_E and not rf.n_theta)
        rounds = 0
        # (room for the step and one iteration of the fit below the cap)
        while (valley_ok and reason == "converged" and rounds < opts.valley_steps
               and counter["it"] + 1 < opts.max_iterations):
            made: dict[str, ProfiledLnE | None] = {}

            def step_point(xk: np.ndarray = x, made: dict = made) -> np.ndarray:
                made["prof"] = final_model(xk)
                return _valley_point(rf, xk, made["prof"], opts, E_min,
                                     dtns if held_mode else None)
            x_new = elog.recorded("valley", "x", step_point)
            prof = made.get("prof")
            if np.array_equal(x_new, x):
                break
            rounds += 1
            phi0 = elog.replay("value", lambda x=x: rf(x))
            record(x_new, "valley")
            # the forces fitted anew at the stepped E (a nearly linear least-squares problem
            # in the force-node displacements); the cap may end the run inside the fit
            x_fit, _, msg = run_block("F", x_new, VALLEY_FIT_ITERATIONS)
            if msg == "max_iterations":
                x, reason = x_fit, msg
                break
            phi1 = elog.replay("value", lambda x=x_fit: rf(x))
            log.info("valley step %d: E %s -> %s, phi %.6e -> %.6e", rounds, _E_dict(rf, x),
                     _E_dict(rf, x_fit), phi0, phi1)
            if not phi1 < phi0:  # no better: back to where the run had converged
                record(x, "valley undone")
                break
            prof = None
            x = x_fit
            x, reason = _loop()
        if prof is None:
            prof = final_model(x)
        return x, reason, prof
    finally:
        if dtns is not None:
            dtns.destroy()


# --- discretization error ---------------------------------------------------------------------

def higher_element(rf: ReducedFunctional) -> str | None:
    """The element a discretization check compares against: P2-P1 above the locking
    threshold, else P2, for a P1 problem; P2-P1 for a P2 problem; None for P2-P1."""
    kind = rf.fp.disc.kind
    if rf.fp.scene.law != "linear":  # hyperelastic laws: P1 and P2 only
        return "P2" if kind == "P1" else None
    locking = any(s.nu > LOCKING_NU for s in rf.fp.scene.subdomains)
    return {"P1": "P2-P1" if locking else "P2", "P2": "P2-P1"}.get(kind)


def discretization_check(rf: ReducedFunctional, x: np.ndarray, *, element: str | None = None,
                         options: EstimateOptions | None = None,
                         max_dofs: int = 300_000) -> dict[str, Any]:
    """An estimate of the discretization error of E at the controls x (an estimate's
    result): E re-estimated on a higher-order model of the same mesh, starting from x's E.
    Collective.

    The model with ``element`` (default :func:`higher_element`) is estimated with
    ``options`` (default: the default options) from x's E and its own initial forces; its E
    over x's E, minus one, is the change the better model asks for — about the discretization
    error of x's E when the higher-order model's own error is much smaller (P1 → P2-P1 on
    the two spheres with ν = 0.49 in the core: +3.4 % against −1.5 %). Tried and not used:
    a one-step (Gauss–Newton) prediction with the forces profiled over a smooth span was off
    by an order of magnitude (+76 % predicted, −4.7 % found), and warm-starting from x's
    nodal forces (tuned to the lower-order model) took 111 iterations instead of 32.
    Skipped, with the reason, above ``max_dofs``.

    Returns:
        ``{"element", "dofs", "E", "relative_change": {subdomain: E_hi / E − 1},
        "iterations", "reason", "seconds"}``, or ``{"element", "skipped": reason}``.
    """
    t0 = time.perf_counter()
    fp = rf.fp
    kind = element or higher_element(rf)
    if kind is None:
        return {"element": None, "skipped": f"no higher-order element than {fp.disc.kind}"}
    if kind == fp.disc.kind:
        raise FemregError(f"discretization check: element {kind!r} is the model's own")
    n_vertices = fp.V.dofmap.index_map.size_global
    msh = fp.meshdata.mesh
    msh.topology.create_entities(1)
    n_edges = msh.topology.index_map(1).size_global
    dofs = 3 * (n_vertices + n_edges) + (len(fp.scene.subdomains) * n_vertices
                                          if kind == "P2-P1" else 0)
    if dofs > max_dofs:
        return {"element": kind, "skipped": f"the {kind} model would have ~{dofs} dofs "
                f"(> max_dofs = {max_dofs})"}
    x = np.asarray(x, dtype=float)
    E_lo, _ = rf.split(x)
    scene = fp.scene.with_E({s.name: float(e) for s, e in zip(fp.scene.subdomains, E_lo)})
    from femreg_fenicsx.nonlinear import forward_problem  # noqa: PLC0415  (imports forward)

    hi = forward_problem(scene, fp.meshdata, discretization=kind, solver=fp.solver,
                         reuse=fp.reuse, options_prefix="femreg_check_")
    try:
        controls: dict[str, list[str]] = {}
        if rf.n_theta:  # start from x's parameter controls, and estimate them again
            rf.set_parameters(x[rf.theta_slice])
            for name, j in rf.theta:
                controls.setdefault(name, []).append(fp.scene.subdomains[j].name)
            for name in controls:
                hi.set_parameter(name, fp.parameter(name))
        rf_hi = ReducedFunctional(hi, rf.targets, rigid_controls=rf.rigid_controls,
                                  parameters=controls)
        res = estimate(rf_hi, options)
        E_hi, _ = rf_hi.split(res.x)
        change = {s.name: float(E_hi[i] / E_lo[i] - 1.0)
                  for i, s in enumerate(fp.scene.subdomains) if not s.reference}
        change.update({name: float(v / x[rf.theta_slice][k] - 1.0) for k, (name, v)
                       in enumerate(res.parameters.items()) if x[rf.theta_slice][k] != 0})
        return {"element": kind, "dofs": hi.dofs, "E": res.E, "relative_change": change,
                "iterations": res.iterations, "reason": res.reason,
                "seconds": time.perf_counter() - t0}
    finally:
        hi.destroy()


#: A basis check that moves ln E by more than this many of its standard deviations makes
#: the estimate untrustworthy (measured on exact same-mesh targets, polynomial degree 4 → 6:
#: Table 1 cases 1.0–1.2, a pinched tube 1.6, a bent tube, whose core E the surfaces do not
#: determine, 9.4)
BASIS_CHECK_STDS = 3.0
#: ... or, where no standard deviation exists, by more than this fraction
BASIS_CHECK_WARN = 0.05


def richer_basis(opts: EstimateOptions) -> EstimateOptions:
    """The options of :func:`basis_check`'s second estimate: the force basis enriched so that
    it contains the first (polynomial degree + 2; Laplace–Beltrami (⌊√k⌋ + 2)² modes, the
    next two 'degrees' on a sphere), without a start check or a basis check of its own."""
    if opts.force_basis == "polynomial":
        return dataclasses.replace(opts, force_degree=opts.force_degree + 2, check_start=False,
                                   basis_check=False)
    if opts.force_basis == "laplace-beltrami":
        k = (math.isqrt(opts.force_modes) + 2) ** 2
        return dataclasses.replace(opts, force_modes=k, check_start=False, basis_check=False)
    raise SceneError("basis check: nodal forces have no richer basis")


def _basis_name(opts: EstimateOptions) -> str:
    return (f"polynomial d={opts.force_degree}" if opts.force_basis == "polynomial"
            else f"laplace-beltrami k={opts.force_modes}")


def basis_check(rf: ReducedFunctional, x: np.ndarray, opts: EstimateOptions,
                lnE_std: dict[str, float] | None) -> dict[str, Any]:
    """The force basis' share in E: E re-estimated with :func:`richer_basis`, started at x (its
    E, and its forces, which the richer basis contains), and the change of ln E per free
    subdomain, in standard deviations where ``lnE_std`` has them. A change within the
    noise is what a richer basis fitting more of the noise does; one far beyond it means
    that the basis' misfit, not the data, decided E (a model error the std, from the
    residuals' size, does not contain: a bent tube's core E, exact targets, −9.2 % with a
    std of 5 %). Collective."""
    t0 = time.perf_counter()
    rich = richer_basis(opts)
    res = estimate(rf, rich, x0=np.asarray(x, dtype=float))
    E0, _ = rf.split(np.asarray(x, dtype=float))
    E1, _ = rf.split(res.x)
    change, in_std = {}, {}
    for i, sd in enumerate(rf.fp.scene.subdomains):
        if sd.reference:
            continue
        change[sd.name] = float(math.log(E1[i] / E0[i]))
        std = (lnE_std or {}).get(sd.name)
        in_std[sd.name] = float(abs(change[sd.name]) / std) if std else None
    return {"basis": _basis_name(opts), "richer": _basis_name(rich), "E": res.E,
            "ln_change": change, "in_std": in_std, "iterations": res.iterations,
            "reason": res.reason, "trusted": res.trusted, "seconds": time.perf_counter() - t0}


def basis_warnings(check: dict[str, Any] | None) -> list[str]:
    """Trust warnings of a :func:`basis_check` result (not collective)."""
    if not check:
        return []
    out = []
    for name, ch in check["ln_change"].items():
        n = check["in_std"].get(name)
        big = n > BASIS_CHECK_STDS if n is not None else abs(ch) > math.log1p(BASIS_CHECK_WARN)
        if big:
            by = (f", {n:.1f} standard deviations" if n is not None
                  else f", over {100 * BASIS_CHECK_WARN:g} % with no standard deviation")
            out.append(f"E[{name}] moves from {check['E'][name] / math.exp(ch):.6g} to "
                       f"{check['E'][name]:.6g} ({100 * math.expm1(ch):+.2g} %{by}) with the "
                       f"richer force basis {check['richer']}: the basis, not the data, "
                       "decides E (a model error its standard deviation does not contain)")
    return out


#: A discretization check that moves E by more than this makes the estimate untrustworthy.
DISCRETIZATION_WARN = 0.05


def discretization_warnings(check: dict[str, Any] | None) -> list[str]:
    """Trust warnings of a :func:`discretization_check` result: E changing by more than
    :data:`DISCRETIZATION_WARN` on the higher-order element (not collective)."""
    if not check or "relative_change" not in check:
        return []
    return [f"E[{name}] changes by {100 * v:+.2g} % on {check['element']}: the mesh is too coarse "
            f"for this element (refine it, or estimate with --element {check['element']})"
            for name, v in check["relative_change"].items() if abs(v) > DISCRETIZATION_WARN]
