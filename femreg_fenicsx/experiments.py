"""The paper's experiments on the two-sphere scene: synthetic targets, Table 1, sensitivity.

Targets of Table 1 are, as in the paper, the deformed moving surfaces of a forward run
(:func:`synthetic_targets`); :func:`analytic_targets` gives the exact deformed spheres of the
composite-sphere solution instead (an oracle: no discretization error in the targets).

All functions are collective on the communicator of the mesh they are given.
"""

from __future__ import annotations

from mpi4py import MPI

import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from femreg_fenicsx.analytic import CompositeSphere
from femreg_fenicsx.exceptions import FemregError
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.mesh import MeshData, build, two_spheres, two_spheres_scene
from femreg_fenicsx.misfit import (
    AnalyticSphere,
    TargetSurface,
    sphere_target,
    target_from_displacement,
)
from femreg_fenicsx.nonlinear import forward_problem
from femreg_fenicsx.optimizer import EstimateOptions, EstimationResult, estimate
from femreg_fenicsx.reduced import ReducedFunctional
from femreg_fenicsx.scene import Scene

__all__ = ["PAPER_TABLE1", "TARGET_KINDS", "analytic_targets", "inward_radial",
           "synthetic_targets", "table1", "table1_case", "sensitivity_study", "tube_forces"]

log = logging.getLogger(__name__)

#: The paper's Table 1: true E, initial guess, recovered E, relative error (%), iterations.
PAPER_TABLE1 = {
    "true_E": [50, 100, 150, 200, 250, 300, 350, 400, 450],
    "initial_E": [100, 200, 200, 300, 300, 400, 400, 500, 500],
    "recovered_E": [51.76, 98.89, 146.98, 202.14, 243.16, 292.07, 330.81, 373.47, 369.07],
    "rel_error_pct": [3.5, -1.1, -2.0, 1.1, -2.7, -2.6, -5.5, -6.6, -18.0],
    "iterations": [100, 33, 11, 8, 5, 6, 4, 5, 4],
}


#: What the targets of :func:`table1_case` and :func:`table1` are: ``"forward"`` (the
#: paper's, the default: a forward run's deformed moving surfaces, :func:`synthetic_targets`),
#: or the composite-sphere solution's deformed spheres (:func:`analytic_targets`) as
#: ``"analytic"`` (exact, :class:`AnalyticSphere`), ``"unbiased"`` (icospheres scaled to be
#: unbiased on average) or ``"faceted"`` (icospheres with their vertices on the sphere and
#: their facets 1.81e-4 R inside it on average: biased).
TARGET_KINDS = ("forward", "analytic", "unbiased", "faceted")


def inward_radial(magnitude: float, center: Sequence[float] = (0.0, 0.0, 0.0)):
    """Callable for a prescribed displacement of ``magnitude`` towards ``center``."""
    c = np.asarray(center, dtype=float)

    def fn(x: np.ndarray) -> np.ndarray:
        d = x - c[:, None]
        return -magnitude * d / np.linalg.norm(d, axis=0)

    return fn


def tube_forces(fp: ForwardProblem, bending: float = 1.0, pinch: float = 0.0) -> np.ndarray:
    """Nodal forces of smooth self-equilibrated loads on a tube bent about the z axis
    (:func:`~femreg_fenicsx.mesh.curved_tube_scene`), φ the polar angle of a force node
    about the z axis (the tube spans −φ_max … φ_max about +x):

    * ``bending``: a traction ``bending`` cos(π φ / φ_max) e_r(φ), e_r = (cos φ, sin φ, 0):
      the middle pushed away from the bend's centre, the ends towards it — the bend opens;
    * ``pinch``: a pressure ``pinch`` cos²(π φ / 2 φ_max) n_z², n the outward normal:
      the tube's top and bottom pressed together around its middle (symmetric about z = 0,
      so it does not bend the tube in its plane) — the cross-section squeezed.

    Each node's share of the surface is that of the P1-consistent pressure load; the rigid
    part (net force and moment) is projected off. Global force vector. Collective (the
    lumped areas)."""
    p = fp.pressure_forces(1.0).reshape(-1, 3)  # inward normal × the node's area share
    area = np.linalg.norm(p, axis=1)
    X = fp.forces.coords
    if len(X) == 0:
        return np.zeros(0)
    phi = np.arctan2(X[:, 1], X[:, 0])
    phi_max = float(np.abs(phi).max())
    if not 0.0 < phi_max < 0.95 * np.pi:
        raise FemregError(f"tube_forces: the force nodes span polar angles up to "
                          f"{np.degrees(phi_max):.1f}°, expected a tube bent about the z axis "
                          "on the +x side, clear of the −x axis (0 < φ_max < 171°)")
    e_r = np.c_[np.cos(phi), np.sin(phi), np.zeros_like(phi)]
    f = (bending * area * np.cos(np.pi * phi / phi_max))[:, None] * e_r
    if pinch:
        nz2 = (p[:, 2] / np.where(area > 0, area, 1.0)) ** 2
        f = f + (pinch * nz2 * np.cos(0.5 * np.pi * phi / phi_max) ** 2)[:, None] * p
    f = f.ravel()
    Q = fp.force_rigid_basis()
    return f - Q @ (Q.T @ f)


def synthetic_targets(scene: Scene, meshdata: MeshData, *, E_true: Mapping[str, float],
                      inward: float | None = None, pressure: float | None = None,
                      tube: tuple[float, float] | None = None,
                      noise: float = 0.0, seed: int = 0, denoise: float = 0.0,
                      smooth: int = 0, solver: str = "mumps") -> dict[str, TargetSurface]:
    """Targets from a forward run with the true E: the deformed moving surfaces.

    The load is an inward radial displacement of ``inward`` on the force boundaries (the
    paper's 0.75, the default when none is given), a uniform ``pressure``, or a curved
    tube's :func:`tube_forces` of ``tube`` = (bending, pinch). ``meshdata`` may be a
    finer mesh than the one used for estimation (no inverse crime). ``noise``: standard deviation of Gaussian noise
    added to every target vertex, in all three directions (same on all ranks: seeded).
    ``denoise``: radius of the local quadric fit that then denoises each target (see
    :meth:`TargetSurface.denoised`; 0: none). ``smooth``: refine each target onto its
    PN-triangle patches this many levels (removes the facet bias of targets from another
    mesh, see :meth:`TargetSurface.smoothed`). ``solver``: of the forward run (one of
    :data:`~femreg_fenicsx.forward.SOLVERS`; pass the estimation's, e.g. ``"cg-gamg"``
    where a direct factorization does not fit in memory).
    """
    if sum(v is not None for v in (inward, pressure, tube)) > 1:
        raise FemregError("synthetic_targets: give at most one of inward, pressure and tube")
    if inward is None and pressure is None and tube is None:
        inward = 0.75
    fp = forward_problem(scene.with_E(dict(E_true)), meshdata, solver=solver,
                        options_prefix="femreg_target_")
    if inward is not None:
        u, _ = fp.solve_prescribed({b.name: inward_radial(inward)
                                    for b in scene.boundaries_with("force")})
    elif pressure is not None:
        u = fp.solve_forces(fp.pressure_forces(pressure))
    else:
        u = fp.solve_forces(tube_forces(fp, *tube))
    rng = np.random.default_rng(seed)
    targets = {}
    for name, nodes in fp.surfaces.items():
        disp = fp.surface_displacement(u, name)
        if noise > 0:
            disp = disp + rng.normal(scale=noise, size=disp.shape)
        target = target_from_displacement(name, nodes.coords, fp.surface_triangles(name), disp)
        targets[name] = target.denoised(denoise).smoothed(smooth)
    u.destroy()
    fp.destroy()
    return targets


def analytic_targets(scene: Scene, *, E_true: Mapping[str, float],
                     inward: float | None = None, pressure: float | None = None,
                     kind: str = "analytic", radii: tuple[float, float] | None = None,
                     subdivisions: int = 5) -> dict[str, AnalyticSphere | TargetSurface]:
    """Targets of the two-sphere scene from the analytic composite sphere
    (:class:`~femreg_fenicsx.analytic.CompositeSphere`): the exact deformed inner and outer
    spheres under the load of :func:`synthetic_targets` (an inward radial displacement of
    ``inward``, 0.75 when neither is given, or a uniform ``pressure``) with the true E.

    With ``kind="analytic"`` they are exact (:class:`AnalyticSphere`): an oracle whose
    residual is zero for the exact displacement, so what remains of an estimate's error is
    the finite-element model's. ``"unbiased"`` and ``"faceted"`` are icospheres of
    ``subdivisions`` (:func:`sphere_target`, with and without ``unbiased``); the faceted
    ones' facets lie 1.81e-4 R inside the sphere on average (5 subdivisions), a bias that
    makes an estimate's error look E-dependent.

    Args:
        scene: A two-sphere scene (:func:`~femreg_fenicsx.mesh.two_spheres_scene`):
            subdomains ``inner`` and ``outer``, moving surfaces ``inner_surface`` and
            ``outer_surface``, the latter the only force boundary.
        E_true: True E by subdomain name (the others: the scene's).
        inward, pressure: The load (at most one).
        kind: ``"analytic"``, ``"unbiased"`` or ``"faceted"``.
        radii: (inner, outer) undeformed radii; default the ``two_spheres`` builder's
            parameters of the scene's mesh (3 and 3.75 unless given).
        subdivisions: Of the icospheres (``"unbiased"``, ``"faceted"``).

    Returns:
        Moving-surface name → target. Not collective.

    Raises:
        FemregError: A scene that is not the two-sphere scene, a load or kind out of range.
    """
    if kind not in TARGET_KINDS[1:]:
        raise FemregError(f"analytic targets: kind = {kind!r}, expected one of "
                          f"{list(TARGET_KINDS[1:])}")
    if inward is not None and pressure is not None:
        raise FemregError("analytic targets: give at most one of inward and pressure")
    if inward is None and pressure is None:
        inward = 0.75
    for what, value in (("inward", inward), ("pressure", pressure)):
        if value is not None and not np.isfinite(value):
            raise FemregError(f"analytic targets: {what} = {value}, expected a finite number")
    scene = scene.with_E(dict(E_true))
    names = {s.name for s in scene.subdomains}
    moving = {b.name for b in scene.moving_boundaries}
    force = [b.name for b in scene.boundaries_with("force")]
    if names != {"inner", "outer"} or moving != {"inner_surface", "outer_surface"} \
            or force != ["outer_surface"]:
        raise FemregError(
            f"analytic targets: scene {scene.name!r} has subdomains {sorted(names)}, moving "
            f"surfaces {sorted(moving)} and force boundaries {force}; expected the two-sphere "
            "scene's ['inner', 'outer'], ['inner_surface', 'outer_surface'] and "
            "['outer_surface']")
    if radii is None:
        if scene.mesh.builder != "two_spheres":
            raise FemregError(f"analytic targets: scene {scene.name!r} takes its mesh from "
                              f"{scene.mesh.file!r}, not the two_spheres builder; give radii="
                              "(inner, outer)")
        params = scene.mesh.params
        radii = (float(params.get("inner_radius", 3.0)), float(params.get("outer_radius", 3.75)))
    a, b = (float(r) for r in radii)
    if not 0 < a < b < np.inf:
        raise FemregError(f"analytic targets: radii = {radii!r}, expected 0 < inner < outer")
    inner, outer = scene.subdomain("inner"), scene.subdomain("outer")
    exact = CompositeSphere(inner.E, inner.nu, outer.E, outer.nu, a=a, b=b, pressure=pressure,
                            u_outer=None if inward is None else -float(inward))
    out: dict[str, AnalyticSphere | TargetSurface] = {}
    for name, r in (("inner_surface", a), ("outer_surface", b)):
        R = r + float(exact.radial_displacement(r))
        if not R > 0:
            raise FemregError(f"analytic targets: {name!r} would move to radius {R:.4g} "
                              f"(inward = {inward}, pressure = {pressure}); expected > 0")
        if kind == "analytic":
            out[name] = AnalyticSphere(name, R)
        else:
            out[name] = sphere_target(name, R, subdivisions=subdivisions,
                                      unbiased=kind == "unbiased")
    return out


def table1_case(meshdata: MeshData, *, true_E: float, initial_E: float, mesh_size: float,
                options: EstimateOptions | None = None, target_meshdata: MeshData | None = None,
                noise: float = 0.0, outdir: Path | None = None, reuse: str = "krylov",
                E_outer: float = 10.0, smooth: int = 0, denoise: float = 0.0, seed: int = 0,
                overwrite: bool = False, targets: str = "forward",
                discretization: str = "P1", solver: str = "mumps", geometry_order: int = 1
                ) -> tuple[dict[str, Any], EstimationResult, ReducedFunctional]:
    """One column of Table 1: recover the inner E from targets made with ``true_E``
    (``overwrite``: replace an earlier run's history in ``outdir``). ``targets``: one of
    :data:`TARGET_KINDS`; the analytic kinds take no ``target_meshdata``, ``noise``,
    ``denoise`` or ``smooth``. ``discretization`` and ``solver``: of the estimation's forward
    problem (and of the forward run that makes ``"forward"`` targets). ``geometry_order``:
    that of ``meshdata`` (1 straight, 2 curved ten-node tetrahedra), recorded in the row."""
    t0 = time.perf_counter()
    _check_target_kind(targets, target_meshdata=target_meshdata, noise=noise,
                       denoise=denoise, smooth=smooth)
    scene = two_spheres_scene(E_inner=initial_E, E_outer=E_outer, mesh_size=mesh_size)
    scene = scene.replace(discretization=discretization)
    if targets == "forward":
        target_map = synthetic_targets(scene, target_meshdata or meshdata,
                                       E_true={"inner": true_E}, inward=0.75, noise=noise,
                                       seed=seed, denoise=denoise, smooth=smooth,
                                       solver=solver)
    else:
        target_map = analytic_targets(scene, E_true={"inner": true_E}, inward=0.75,
                                      kind=targets)
    fp = ForwardProblem(scene, meshdata, reuse=reuse, solver=solver)
    rf = ReducedFunctional(fp, target_map)
    res = estimate(rf, options, outdir=outdir, overwrite=overwrite)
    rec = {"true_E": true_E, "initial_E": initial_E, "recovered_E": res.E["inner"],
           "rel_error": (res.E["inner"] - true_E) / true_E, "iterations": res.iterations,
           "phi": res.phi, "rms_error": res.rms_error, "reason": res.reason,
           "seconds": time.perf_counter() - t0, "factorizations": fp.stats.factorizations,
           "factorize_s": fp.stats.factorize_s, "dofs": fp.dofs,
           "discretization": fp.disc.kind, "geometry_order": int(geometry_order),
           "lnE_std": (res.lnE_std or {}).get("inner"), "warnings": res.warnings,
           "valley_steps": sum(t["valley_steps"] for t in res.trials)}
    return rec, res, rf


def table1(comm: MPI.Comm, *, mesh_size: float = 0.5,
           true_E: Sequence[float] = PAPER_TABLE1["true_E"],
           initial_E: Sequence[float] = PAPER_TABLE1["initial_E"],
           options: EstimateOptions | None = None, target_mesh_size: float | None = None,
           noise: float = 0.0, reuse: str = "krylov", smooth: int = 0,
           denoise: float = 0.0, seed: int = 0,
           outdir: Path | None = None, overwrite: bool = False,
           targets: str = "forward", discretization: str = "P1",
           solver: str = "mumps", geometry_order: int = 1) -> list[dict[str, Any]]:
    """The paper's Table 1 on our solver. Writes ``table1.json`` as each case finishes
    (``overwrite``: replace an earlier run's case histories in ``outdir``).

    Case k's noise (if any) is drawn with seed ``seed + k``: independent realizations.
    ``targets``: one of :data:`TARGET_KINDS` (default ``"forward"``, the paper's;
    ``"analytic"``: the exact deformed spheres, an oracle). ``geometry_order``: of the
    two-sphere meshes (estimation and target mesh): 1 straight-sided (default) or 2 curved
    ten-node tetrahedra."""
    from femreg_fenicsx.report import write_json  # noqa: PLC0415

    if len(true_E) != len(initial_E):
        raise FemregError("table1: true_E and initial_E must have the same length")
    _check_target_kind(targets, target_meshdata=target_mesh_size, noise=noise,
                       denoise=denoise, smooth=smooth)
    md = _two_spheres_mesh(comm, mesh_size, geometry_order)
    md_t = (_two_spheres_mesh(comm, target_mesh_size, geometry_order) if target_mesh_size
            else None)
    rows: list[dict[str, Any]] = []
    for k, (Et, E0) in enumerate(zip(true_E, initial_E)):
        case_dir = None if outdir is None else Path(outdir) / f"case_E{Et:g}"
        rec, res, rf = table1_case(md, true_E=float(Et), initial_E=float(E0),
                                   mesh_size=mesh_size, options=options,
                                   target_meshdata=md_t, noise=noise, outdir=case_dir,
                                   reuse=reuse, smooth=smooth, denoise=denoise,
                                   seed=seed + k, overwrite=overwrite, targets=targets,
                                   discretization=discretization, solver=solver,
                                   geometry_order=geometry_order)
        rows.append(rec)
        log.info("true E %g: recovered %.4f (%+.3f %%) in %d iterations, %.1f s", Et,
                 rec["recovered_E"], 100 * rec["rel_error"], rec["iterations"], rec["seconds"])
        rf.fp.destroy()
        if outdir is not None:
            write_json(Path(outdir) / "table1.json",
                       {"mesh_size": mesh_size, "geometry_order": geometry_order,
                        "targets": targets,
                        "target_mesh_size": target_mesh_size,
                        "noise": noise, "seed": seed, "denoise_targets": denoise,
                        "smooth_targets": smooth, "ranks": comm.size,
                        "options": dataclasses.asdict(options or EstimateOptions()),
                        "cases": rows, "paper": PAPER_TABLE1}, comm)
    return rows


def _two_spheres_mesh(comm: MPI.Comm, mesh_size: float, geometry_order: int) -> MeshData:
    """The two-sphere mesh as :func:`~femreg_fenicsx.mesh.two_spheres` builds it, with
    ``geometry_order`` (1: exactly that call; 2: curved ten-node tetrahedra)."""
    if geometry_order == 1:
        return two_spheres(comm, mesh_size=mesh_size)
    return build("two_spheres", comm, mesh_size=mesh_size, inner_radius=3.0,
                 outer_radius=3.75, geometry_order=geometry_order)


def _check_target_kind(kind: str, *, target_meshdata: Any, noise: float, denoise: float,
                       smooth: int) -> None:
    """Refuse an unknown target kind, and options that only forward-run targets take."""
    if kind not in TARGET_KINDS:
        raise FemregError(f"table1: targets = {kind!r}, expected one of {list(TARGET_KINDS)}")
    if kind == "forward":
        return
    given = [name for name, value in (("a target mesh", target_meshdata is not None),
                                      ("noise", noise > 0), ("denoise", denoise > 0),
                                      ("smooth", smooth > 0)) if value]
    if given:
        raise FemregError(f"table1: targets = {kind!r} are the exact deformed spheres, which "
                          f"take no {', '.join(given)}; expected targets = 'forward' for those")


def sensitivity_study(comm: MPI.Comm, *, mesh_size: float = 0.5,
                      E_inner: Sequence[float] = (20, 50, 100, 200, 400, 700, 1000),
                      forces: Sequence[float] = (0.25, 0.5, 1.0, 1.5, 2.0),
                      E_outer: float = 10.0, force_for_E: float = 1.0,
                      E_for_force: Sequence[float] = (50.0, 100.0, 400.0)) -> dict[str, Any]:
    """The paper's Figs. 3–4: deformed inner and outer radius against inner E (at a fixed
    force) and against force magnitude (at fixed E). The force is a nodal force of the
    given magnitude towards the centre on every outer-surface node; ν 0.40 inner, 0.35 outer.
    """
    md = two_spheres(comm, mesh_size=mesh_size)
    scene = two_spheres_scene(E_inner=100.0, E_outer=E_outer, mesh_size=mesh_size)
    fp = ForwardProblem(scene, md)
    X = fp.forces.coords
    direction = -(X / np.linalg.norm(X, axis=1)[:, None]).ravel()

    def radii(E_in: float, magnitude: float) -> tuple[float, float]:
        fp.set_E({"inner": E_in})
        u = fp.solve_forces(magnitude * direction, project=True)
        out = []
        for name in ("inner_surface", "outer_surface"):
            nodes = fp.surfaces[name]
            p = nodes.coords + fp.surface_displacement(u, name)
            out.append(float(np.linalg.norm(p, axis=1).mean()))
        u.destroy()
        return out[0], out[1]

    vs_E = [radii(float(E), force_for_E) for E in E_inner]
    vs_F = {float(E): [radii(float(E), float(m)) for m in forces] for E in E_for_force}
    fp.destroy()
    return {"E_inner": list(E_inner), "force_for_E": force_for_E,
            "inner_radius_vs_E": [r[0] for r in vs_E], "outer_radius_vs_E": [r[1] for r in vs_E],
            "forces": list(forces),
            "inner_radius_vs_force": {k: [r[0] for r in v] for k, v in vs_F.items()},
            "outer_radius_vs_force": {k: [r[1] for r in v] for k, v in vs_F.items()}}
