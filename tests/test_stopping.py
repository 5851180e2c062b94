"""The scaled stopping rule has no hidden units or scene assumptions: the same scene in mm
instead of cm stops at the same iteration with the same E, and a scene whose force nodes
carry no target still converges."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import dataclasses

from mpi4py import MPI

import pytest

from femreg_fenicsx import ForwardProblem, mesh as meshmod
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.optimizer import EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional


def _spheres_run(msh, scale, basis, valley_steps=None):
    md = meshmod.load(msh, MPI.COMM_WORLD)
    md.mesh.geometry.x[:] *= scale  # cm -> mm with scale 10
    scene = meshmod.two_spheres_scene(mesh_size=0.8, E_inner=200.0)
    targets = synthetic_targets(scene, md, E_true={"inner": 150.0}, inward=0.75 * scale)
    fp = ForwardProblem(scene, md)
    opts = EstimateOptions(force_basis=basis)
    if valley_steps is not None:
        opts = dataclasses.replace(opts, valley_steps=valley_steps)
    res = estimate(ReducedFunctional(fp, targets), opts)
    fp.destroy()
    return res


@pytest.mark.parametrize("basis, valley_steps, its_slack", [
    ("nodal", 0, 0), ("nodal", None, 3), ("polynomial", None, 3)])
def test_same_scene_in_mm_and_cm(sphere_msh, basis, valley_steps, its_slack):
    """Two spheres (mesh size 0.8) and their targets scaled by 10: E to 1e-4 and the same
    iteration count (measured without valley steps: nodal 9 and 9, E bitwise equal). Before the objective was made dimensionless (scaled by its value at
    rest) the nodal run stopped after 18 and 8 iterations with E 2e-3 apart. With the
    default valley step (converged at 9, then a step and the forces fitted anew) the nodal
    step comes from CGLS stopped at a relative tolerance, whose rounding differs between
    the two scalings (measured: stepped E 149.98024 and 149.97889), so the runs end 32 and
    33 iterations in, E 2.3e-5 apart: the rule is unit-free, the step's last digits are not.
    The polynomial basis (its profiled model a small dense one): 19 and 19, E 4e-6 apart."""
    cm = _spheres_run(sphere_msh(0.8), 1.0, basis, valley_steps)
    mm = _spheres_run(sphere_msh(0.8), 10.0, basis, valley_steps)
    assert cm.reason == mm.reason == "converged"
    assert mm.E["inner"] == pytest.approx(cm.E["inner"], rel=1e-4)
    assert abs(mm.iterations - cm.iterations) <= its_slack, (cm.iterations, mm.iterations)
    assert mm.rms_error == pytest.approx(10 * cm.rms_error, rel=0.5)


def test_force_nodes_without_targets(box_mesh, box_scene):
    """The layered box loaded on its top face, which is not a moving surface (only the
    interface and the sides are): the force nodes have no targets. Polynomial forces, zero
    initial forces (no target to move the force nodes onto), exact targets of a uniform pressure: from E 3x
    too low and 2x too high, each within 2 %: with no target on the loaded face, E and the
    forces trade off along a flat valley, and where the run stops in it depends on the
    stack (measured −0.05 % / −1.7 % on 0.5.2, −0.72 % / −1.77 % on 0.11)."""
    bnds = tuple(dataclasses.replace(b, moving=b.name in ("interface", "sides"))
                 for b in box_scene.boundaries)
    scene = dataclasses.replace(box_scene, boundaries=bnds)
    targets = synthetic_targets(scene, box_mesh, E_true={"top": 30.0}, pressure=1.0)
    for E0, tol in ((10.0, 2e-2), (60.0, 2e-2)):
        fp = ForwardProblem(scene.with_E({"top": E0}), box_mesh)
        res = estimate(ReducedFunctional(fp, targets),
                       EstimateOptions(force_basis="polynomial", initial_forces="zero"))
        fp.destroy()
        assert res.reason == "converged", (E0, res.warnings)
        assert res.E["top"] == pytest.approx(30.0, rel=tol), E0


@pytest.mark.parametrize("mode, start, basis, true_E, initial_E", [
    ("joint", "dirichlet", "nodal", 150.0, 200.0),
    ("joint", "dirichlet", "nodal", 200.0, 300.0),
    ("joint", "dirichlet", "polynomial", 150.0, 200.0),
    ("alternating", "zero", "nodal", 350.0, 400.0)])
def test_valley_step(sphere_mesh, mode, start, basis, true_E, initial_E):
    """Table 1 cases at mesh size 0.8 that stop in a valley where E and the forces trade
    off: the stopping rule judges E with the forces (or force nodes) held, and calls a point
    converged that E would still leave with the forces following. Without the valley step
    the run ends there, flagged (measured on 0.5.2 / 0.11: joint 150 −0.179 / −0.182 %,
    200 −0.232 / −0.234 %, polynomial forces 150 −0.135 %, the alternation from zero forces
    350 −0.154 / −0.260 %, each a valley warning); with it — ln E moved by its profiled
    Gauss–Newton step, the forces fitted anew, kept since Φ fell — it ends within 0.1 %
    (measured −0.005 %, −0.014 %, +0.057 %, −0.010 %), trusted."""
    md = sphere_mesh(0.8)
    scene = meshmod.two_spheres_scene(E_inner=initial_E, mesh_size=0.8)
    targets = synthetic_targets(scene, md, E_true={"inner": true_E}, inward=0.75)
    out = {}
    for steps in (0, 3):
        fp = ForwardProblem(scene, md)
        out[steps] = estimate(ReducedFunctional(fp, targets), EstimateOptions(
            mode=mode, initial_forces=start, force_basis=basis, valley_steps=steps))
        fp.destroy()
    stuck, moved = out[0], out[3]
    err = {k: abs(r.E["inner"] / true_E - 1) for k, r in out.items()}
    # without the step: stopped short, and the result says so
    assert err[0] > 1e-3 and not stuck.trusted, (stuck.E, stuck.warnings)
    assert any("valley" in w for w in stuck.warnings), stuck.warnings
    # with it: a valley record in the history, E within 0.1 %, nothing to warn about
    assert any(r["block"] == "valley" for r in moved.history)
    assert moved.trials[-1]["valley_steps"] >= 1 and stuck.trials[-1]["valley_steps"] == 0
    assert moved.reason == "converged" and moved.trusted, moved.warnings
    assert err[3] < 1e-3 and err[3] < err[0] / 1.5, err
    assert moved.phi < stuck.phi
