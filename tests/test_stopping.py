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


def _spheres_run(msh, scale, basis):
    md = meshmod.load(msh, MPI.COMM_WORLD)
    md.mesh.geometry.x[:] *= scale  # cm -> mm with scale 10
    scene = meshmod.two_spheres_scene(mesh_size=0.8, E_inner=200.0)
    targets = synthetic_targets(scene, md, E_true={"inner": 150.0}, inward=0.75 * scale)
    fp = ForwardProblem(scene, md)
    res = estimate(ReducedFunctional(fp, targets), EstimateOptions(force_basis=basis))
    fp.destroy()
    return res


@pytest.mark.parametrize("basis, its_slack", [("nodal", 0), ("polynomial", 3)])
def test_same_scene_in_mm_and_cm(sphere_msh, basis, its_slack):
    """Two spheres (mesh size 0.8) and their targets scaled by 10: E to 1e-4 and the same
    iteration count (measured: nodal 19 and 19, polynomial 24 and 24, E equal to 1e-12). Before the objective
    was made dimensionless (scaled by its value at rest) the nodal run stopped after 18 and
    8 iterations with E 2e-3 apart."""
    cm = _spheres_run(sphere_msh(0.8), 1.0, basis)
    mm = _spheres_run(sphere_msh(0.8), 10.0, basis)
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
