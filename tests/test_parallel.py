"""Serial and parallel runs agree: the same .msh read on COMM_SELF (each rank, a serial
reference) and on COMM_WORLD gives the same surface displacements and force vectors in
node-id order. On one rank the two coincide, so the comparisons are marked ``mpi`` and
skipped there (tests/conftest.py); the child-job test runs serially and starts 2 ranks."""

import femreg_fenicsx  # noqa: F401, I001

import subprocess
import sys
import textwrap

from mpi4py import MPI

import numpy as np
import pytest
from conftest import REPO, clean_mpi_env, mpi_launcher, rel_diff

from femreg_fenicsx import ForwardProblem
from femreg_fenicsx import mesh as meshmod

H = 0.4
TOL = 1e-10


def _serial_and_parallel(scene, path):
    """(serial, parallel) ForwardProblems of ``scene`` on the .msh ``path``; destroyed after."""
    serial = ForwardProblem(scene, meshmod.load(path, MPI.COMM_SELF),
                            options_prefix="femreg_serial_")
    par = ForwardProblem(scene, meshmod.load(path, MPI.COMM_WORLD),
                         options_prefix="femreg_parallel_")
    yield serial, par
    par.destroy()
    serial.destroy()


@pytest.fixture(scope="module")
def sphere_pair(sphere_msh):
    """(serial, parallel) ForwardProblems of the floating two-sphere scene."""
    yield from _serial_and_parallel(meshmod.two_spheres_scene(mesh_size=H), sphere_msh(H))


@pytest.fixture(scope="module")
def box_pair(box_msh, box_scene):
    """(serial, parallel) ForwardProblems of the layered box (fixed bottom face)."""
    yield from _serial_and_parallel(box_scene, box_msh)


@pytest.mark.mpi
def test_same_mesh_and_node_sets(sphere_pair, box_pair):
    for serial, par in (sphere_pair, box_pair):
        assert serial.comm.size == 1 and par.comm.size == MPI.COMM_WORLD.size
        assert serial.dofs == par.dofs
        np.testing.assert_array_equal(serial.forces.node_ids, par.forces.node_ids)
        # (coordinates agree to round-off: the parallel mesh's geometry passes through ghosting)
        np.testing.assert_allclose(par.forces.coords, serial.forces.coords, rtol=0, atol=1e-12)
        assert sorted(serial.surfaces) == sorted(par.surfaces)
        for name in serial.surfaces:
            np.testing.assert_array_equal(serial.surfaces[name].node_ids,
                                          par.surfaces[name].node_ids)
            np.testing.assert_allclose(par.surfaces[name].coords,
                                       serial.surfaces[name].coords, rtol=0, atol=1e-12)


@pytest.mark.mpi
def test_pressure_forces_are_the_same(sphere_pair, box_pair):
    for serial, par in (sphere_pair, box_pair):
        fs, fp_ = serial.pressure_forces(1.0), par.pressure_forces(1.0)
        assert fs.shape == fp_.shape == (serial.n_force_controls,)
        assert rel_diff(fp_, fs) <= 1e-12
        # identical on every rank of the parallel problem
        assert rel_diff(MPI.COMM_WORLD.bcast(fp_, root=0), fp_) == 0.0


@pytest.mark.mpi
def test_floating_pressure_same_displacement(sphere_pair):
    serial, par = sphere_pair
    us = serial.solve_forces(serial.pressure_forces(1.0))
    up = par.solve_forces(par.pressure_forces(1.0))
    assert par.treatment == serial.treatment
    for name in ("inner_surface", "outer_surface"):
        ds, dp = serial.surface_displacement(us, name), par.surface_displacement(up, name)
        assert np.abs(ds).max() > 1e-3
        assert rel_diff(dp, ds) <= TOL, name
    us.destroy()
    up.destroy()


@pytest.mark.mpi
def test_layered_box_same_displacement(box_pair):
    serial, par = box_pair
    rng = np.random.default_rng(2024)  # same on all ranks
    f = serial.pressure_forces(1.0) + 0.1 * rng.standard_normal(serial.n_force_controls)
    us, up = serial.solve_forces(f), par.solve_forces(f)
    for name in ("top_face", "interface"):
        ds, dp = serial.surface_displacement(us, name), par.surface_displacement(up, name)
        assert np.abs(ds).max() > 1e-3
        assert rel_diff(dp, ds) <= TOL, name
    # restrict_to_forces: the same global vector
    assert rel_diff(par.restrict_to_forces(up), serial.restrict_to_forces(us)) <= TOL
    us.destroy()
    up.destroy()


@pytest.mark.mpi
def test_prescribed_displacement_same(sphere_pair):
    serial, par = sphere_pair

    def inward(x):
        return -0.75 * x / np.linalg.norm(x, axis=0)

    us, rs = serial.solve_prescribed({"outer_surface": inward})
    up, rp = par.solve_prescribed({"outer_surface": inward})
    ds = serial.surface_displacement(us, "inner_surface")
    dp = par.surface_displacement(up, "inner_surface")
    assert rel_diff(dp, ds) <= TOL
    assert rel_diff(rp, rs) <= 1e-9
    us.destroy()
    up.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("kind", ["P2", "P2-P1"])
@pytest.mark.parametrize("case", ["spheres", "box"])
def test_higher_order_serial_equals_parallel(sphere_msh, box_msh, box_scene, kind, case):
    """P2 and mixed u–p: the load map B, the vertex map S, the 3-2-1 support (floating) and
    the Dirichlet-to-Neumann map give the serial answers on several ranks."""
    if case == "spheres":
        scene, path = meshmod.two_spheres_scene(mesh_size=0.8), sphere_msh(0.8)
    else:
        scene, path = box_scene, box_msh
    scene = scene.replace(discretization=kind)
    pair = _serial_and_parallel(scene, path)
    serial, par = next(pair)
    assert serial.dofs == par.dofs
    rng = np.random.default_rng(7)  # same on all ranks
    f = serial.pressure_forces(1.0)
    f = f + 0.05 * np.abs(f).max() * rng.standard_normal(f.size)
    if serial.floating:
        Q = serial.force_rigid_basis()
        f = f - Q @ (Q.T @ f)
    us, up = serial.solve_forces(f), par.solve_forces(f)
    for name in serial.surfaces:
        ds, dp = serial.surface_displacement(us, name), par.surface_displacement(up, name)
        assert np.abs(ds).max() > 1e-4
        assert rel_diff(dp, ds) <= TOL, name
    assert rel_diff(par.force_gradient(up), serial.force_gradient(us)) <= TOL
    w = 0.01 * rng.standard_normal(serial.n_force_controls)
    assert rel_diff(par.dirichlet_to_neumann().apply(w),
                    serial.dirichlet_to_neumann().apply(w)) <= 1e-9
    us.destroy()
    up.destroy()
    next(pair, None)


CHILD = """
import femreg_fenicsx
from mpi4py import MPI
import numpy as np
from femreg_fenicsx import ForwardProblem
from femreg_fenicsx import mesh as meshmod

path, H = {path!r}, {h!r}
scene = meshmod.two_spheres_scene(mesh_size=H)
inward = lambda x: -0.75 * x / np.linalg.norm(x, axis=0)
out = {{}}
for name, comm in (("serial", MPI.COMM_SELF), ("parallel", MPI.COMM_WORLD)):
    fp = ForwardProblem(scene, meshmod.load(path, comm), options_prefix=name + "_")
    u, reactions = fp.solve_prescribed({{"outer_surface": inward}})
    out[name] = (fp.surface_displacement(u, "inner_surface"), reactions)
    u.destroy()
    fp.destroy()
rel = max(np.linalg.norm(out["parallel"][i] - out["serial"][i]) / np.linalg.norm(out["serial"][i])
          for i in (0, 1))
print(f"rank {{MPI.COMM_WORLD.rank}} of {{MPI.COMM_WORLD.size}}: rel {{rel:.3e}}", flush=True)
assert MPI.COMM_WORLD.size == 2 and rel <= 1e-10, rel
"""


@pytest.mark.serial
def test_solve_prescribed_on_two_ranks_subprocess(sphere_msh, shared_tmp):
    """solve_prescribed on 2 ranks (a child MPI job, so that a crash is a failure here)."""
    launcher = mpi_launcher()
    assert launcher is not None, f"no MPI launcher for {MPI.Get_library_version()!r}"
    script = shared_tmp / "prescribed_two_ranks.py"
    script.write_text(textwrap.dedent(CHILD.format(path=str(sphere_msh(H)), h=H)))
    env = clean_mpi_env()
    env["PYTHONPATH"] = str(REPO) + ((":" + env["PYTHONPATH"]) if env.get("PYTHONPATH") else "")
    proc = subprocess.run([*launcher, "-n", "2", sys.executable, str(script)], env=env,
                          capture_output=True, text=True, timeout=300, cwd=str(REPO))
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-2000:], proc.stderr[-3000:])
    assert proc.stdout.count("of 2: rel") == 2, proc.stdout
