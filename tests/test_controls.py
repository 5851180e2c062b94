"""Parameters of the law other than E as controls: ν per subdomain and a user parameter,
estimated jointly with E and the forces (``ReducedFunctional(parameters=...)``)."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import dataclasses
import json
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest
import ufl

from conftest import check_rates, taylor
from femreg_fenicsx import ForwardProblem, cli, mesh as meshmod
from femreg_fenicsx.exceptions import FemregError, SceneError
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.forms import isotropic_stress
from femreg_fenicsx.optimizer import EstimateOptions, estimate, initial_forces
from femreg_fenicsx.reduced import ReducedFunctional

NU_TRUE = 0.42
E_TRUE = 30.0


def fibre_law(eps, p):
    """Transversely isotropic: isotropic plus a fibre stiffness k_f along e_z."""
    a = ufl.as_vector([0.0, 0.0, 1.0])
    A = ufl.outer(a, a)
    return isotropic_stress(eps, p) + p["k_f"] * ufl.inner(A, eps) * A


def _box(scene, E_top, nu_top):
    """The layered box with its sides as moving surfaces (their bulging shows ν) and the
    top layer's E and ν given."""
    subs = (scene.subdomains[0], dataclasses.replace(scene.subdomains[1], E=E_top, nu=nu_top))
    bnds = tuple(dataclasses.replace(b, moving=True) if b.name == "sides" else b
                 for b in scene.boundaries)
    return dataclasses.replace(scene, subdomains=subs, boundaries=bnds)


@pytest.fixture(scope="module")
def box_targets(box_mesh, box_scene):
    """Targets of a uniform top pressure on the box with E_top = 30, ν_top = 0.42."""
    return synthetic_targets(box_scene_(box_scene), box_mesh, E_true={"top": E_TRUE},
                             pressure=1.0)


def box_scene_(scene):
    return _box(scene, E_TRUE, NU_TRUE)


def _start(rf):
    return rf.join(rf.initial_controls()[rf.E_slice], initial_forces(rf))


def test_gradient_with_parameter_controls_taylor(box_mesh, box_scene, box_targets):
    """∇Φ in the control vector [E, f, ν_top, k_f(bottom)]: Taylor rates >= 1.9 along a
    random direction that moves every control, θ included."""
    scene = box_scene_(box_scene)
    scene = dataclasses.replace(scene, subdomains=(
        scene.subdomains[0], dataclasses.replace(scene.subdomains[1], E=45.0, nu=0.35)))
    fp = ForwardProblem(scene, box_mesh, law=fibre_law,
                        parameters={"k_f": {"bottom": 4.0, "top": 0.0}})
    # the plain closest point at the open targets' rims: with their tangent skirts (the
    # default) the sides' top corner vertex, on the box's symmetry plane, sits on the crease
    # where the two sides' skirts meet (concave from inside the box), where Φ has a kink:
    # the remainder fell to first order at that vertex (rate 1.39 at the smallest ε)
    targets = {k: dataclasses.replace(t, rim="closest") for k, t in box_targets.items()}
    rf = ReducedFunctional(fp, targets, parameters={"nu": ["top"], "k_f": ["bottom"]})
    assert rf.theta_names == ["nu[top]", "k_f[bottom]"]
    x = _start(rf)
    np.testing.assert_allclose(x[rf.theta_slice], [0.35, 4.0])
    rng = np.random.default_rng(7)
    dx = np.zeros(rf.size)
    dx[rf.E_slice] = 0.05 * x[rf.E_slice]
    dx[rf.F_slice] = 0.05 * np.abs(x[rf.F_slice]).max() * rng.standard_normal(rf.n_F)
    dx[rf.theta_slice] = [0.03, 1.0]
    check_rates(*taylor(rf, x, dx, 1.0))
    # the θ part of the gradient alone against a central difference
    g = rf.gradient(x)
    for k in range(rf.n_theta):
        e = np.zeros(rf.size)
        e[rf.theta_slice.start + k] = 1e-4 * max(abs(x[rf.theta_slice][k]), 1.0)
        fd = (rf(x + e) - rf(x - e)) / (2 * e[rf.theta_slice.start + k])
        assert g[rf.theta_slice][k] == pytest.approx(fd, rel=1e-4), rf.theta_names[k]
    fp.destroy()


@pytest.mark.parametrize("E0, nu0", [(10.0, 0.30), (60.0, 0.20)],
                         ids=["E-3x-low", "E-2x-high"])
def test_box_recovers_E_and_nu(box_mesh, box_scene, box_targets, E0, nu0):
    """The top layer's E and ν together from exact targets (its sides' bulging separates
    them), from E 3x too low and 2x too high and ν far off: within 0.5 % and 0.002."""
    fp = ForwardProblem(_box(box_scene, E0, nu0), box_mesh)
    rf = ReducedFunctional(fp, box_targets, parameters={"nu": ["top"]})
    res = estimate(rf, EstimateOptions(force_basis="polynomial"))
    assert res.reason == "converged" and res.trusted, res.warnings
    assert res.correlations == {}  # none above the limit: E and ν are each determined
    assert res.E["top"] == pytest.approx(E_TRUE, rel=5e-3)
    assert res.parameters["nu[top]"] == pytest.approx(NU_TRUE, abs=2e-3)
    assert set(res.parameter_std) == {"nu[top]"} and res.parameter_std["nu[top]"] < 0.01
    assert "parameters" in res.history[-1]
    fp.destroy()


def test_sphere_nu_control_recovers_the_bulk_modulus(sphere_mesh):
    """Two spheres under the paper's inward load: the core is compressed almost uniformly,
    so its bulk modulus K = E / (3(1 − 2ν)) is what the data see. Targets with ν_core = 0.45,
    E = 150; estimated from ν = 0.40, E = 200: K within 0.5 %, and E and ν flagged as
    correlated (the box above, whose sides bulge, separates them)."""
    md = sphere_mesh(0.8)
    truth = meshmod.two_spheres_scene(mesh_size=0.8, nu_inner=0.45)
    targets = synthetic_targets(truth, md, E_true={"inner": 150.0})
    fp = ForwardProblem(meshmod.two_spheres_scene(mesh_size=0.8, E_inner=200.0), md)
    rf = ReducedFunctional(fp, targets, parameters={"nu": ["inner"]})
    res = estimate(rf, EstimateOptions(force_basis="polynomial"))
    assert res.reason == "converged"
    E, nu = res.E["inner"], res.parameters["nu[inner]"]

    def bulk(E, nu):
        return E / (3 * (1 - 2 * nu))

    assert bulk(E, nu) == pytest.approx(bulk(150.0, 0.45), rel=5e-3)
    assert 0.43 < nu < 0.47  # moved from 0.40 towards the truth
    # but E and ν are not each determined, and the result says so
    assert abs(res.correlations["ln E[inner] ~ nu[inner]"]) > 0.98 and not res.trusted
    fp.destroy()


def test_nu_bounds_hold_and_are_reported(box_mesh, box_scene, box_targets):
    """A ν upper bound below the truth: the estimate stops on it and is not trusted."""
    fp = ForwardProblem(_box(box_scene, 60.0, 0.2), box_mesh)
    rf = ReducedFunctional(fp, box_targets, parameters={"nu": ["top"]})
    res = estimate(rf, EstimateOptions(force_basis="polynomial", max_iterations=120,
                                       parameter_bounds={"nu": (0.05, 0.35)}))
    assert res.parameters["nu[top]"] == pytest.approx(0.35, abs=1e-9)
    assert not res.trusted
    assert any("nu[top]" in w and "upper bound" in w for w in res.warnings), res.warnings
    fp.destroy()


@pytest.mark.parametrize("parameters, message", [
    ({"E": ["top"]}, "E is always a control"),
    ({"mu": ["top"]}, "'mu' is not a parameter of the law"),
    ({"nu": ["middle"]}, "unknown subdomain 'middle'"),
    ({"nu": "top"}, "expected a list of subdomain names"),
    ({"nu": ["top", "top"]}, "given twice"),
    (["nu"], "expected a mapping"),
])
def test_bad_parameter_controls_are_refused(box_mesh, box_scene, box_targets, parameters,
                                            message):
    fp = ForwardProblem(box_scene_(box_scene), box_mesh)
    with pytest.raises(SceneError, match=message):
        ReducedFunctional(fp, box_targets, parameters=parameters)
    fp.destroy()


@pytest.mark.parametrize("bounds", [{"nu": (0.4, 0.3)}, {"nu": (0.1,)}, {"nu": ("a", 1)},
                                    {"nu": (float("nan"), 0.4)}])
def test_bad_parameter_bounds_are_refused(bounds):
    with pytest.raises(SceneError, match="parameter_bounds"):
        EstimateOptions(parameter_bounds=bounds)


def test_resume_refuses_other_parameter_controls(box_mesh, box_scene, box_targets, shared_tmp):
    """A checkpoint of a run with ν as a control does not resume a run without it."""
    opts = EstimateOptions(force_basis="polynomial", max_iterations=3)
    fp = ForwardProblem(_box(box_scene, 60.0, 0.2), box_mesh)
    rf = ReducedFunctional(fp, box_targets, parameters={"nu": ["top"]})
    estimate(rf, opts, outdir=shared_tmp)
    rf_plain = ReducedFunctional(fp, box_targets)
    with pytest.raises(FemregError, match="belongs to another problem"):
        estimate(rf_plain, opts, outdir=shared_tmp, resume=True)
    res = estimate(rf, dataclasses.replace(opts, max_iterations=6), outdir=shared_tmp,
                   resume=True)
    assert res.iterations == 6 and "nu[top]" in res.parameters
    fp.destroy()


@pytest.mark.mpi
def test_parameter_controls_serial_equals_parallel(box_msh, box_scene, box_targets):
    """E and ν estimated on COMM_WORLD equal a COMM_SELF run of the same .msh (rank 0)."""
    comm = MPI.COMM_WORLD
    opts = EstimateOptions(force_basis="polynomial")

    def run(md, targets):
        fp = ForwardProblem(_box(box_scene, 60.0, 0.2), md)
        rf = ReducedFunctional(fp, targets, parameters={"nu": ["top"]})
        res = estimate(rf, opts)
        fp.destroy()
        return res.E["top"], res.parameters["nu[top]"], res.iterations

    par = run(meshmod.load(box_msh, comm), box_targets)
    ser = None
    if comm.rank == 0:
        md = meshmod.load(box_msh, MPI.COMM_SELF)
        ser = run(md, synthetic_targets(box_scene_(box_scene), md, E_true={"top": E_TRUE},
                                        pressure=1.0))
    ser = comm.bcast(ser, root=0)
    assert par[0] == pytest.approx(ser[0], rel=1e-6)
    assert par[1] == pytest.approx(ser[1], rel=1e-6)
    assert abs(par[2] - ser[2]) <= 2


def _spheres_toml(path, msh):
    """The shipped spheres.toml on the coarse test mesh (shared path, written by rank 0)."""
    text = (Path(femreg_fenicsx.__file__).resolve().parents[1] / "meshes" / "spheres.toml"
            ).read_text().replace('file = "spheres.msh"', f'file = "{msh}"')
    assert str(msh) in text
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(text)
    MPI.COMM_WORLD.Barrier()
    return path


def test_cli_estimates_a_parameter(sphere_msh, shared_tmp, capsys):
    """femreg estimate --estimate-parameter nu:inner on the spheres' inward load (targets
    with the scene's own ν = 0.40, E = 150): the bulk modulus comes back within 0.5 %, but E
    and ν trade along it (E ≈ 106, ν ≈ 0.43), and the run says so: their profiled
    correlation is reported and the exit status is 3 (not trustworthy)."""
    scene = _spheres_toml(shared_tmp / "s.toml", sphere_msh(0.8))
    out = shared_tmp / "est"
    assert cli.main(["estimate", str(scene), "-o", str(out), "--synthetic-inward", "0.75",
                     "--true-E", "inner=150", "--estimate-parameter", "nu:inner",
                     "--force-basis", "polynomial"]) == 3
    MPI.COMM_WORLD.Barrier()
    data = json.loads((out / "result.json").read_text())
    nu, E = data["parameters"]["nu[inner]"], data["E"]["inner"]
    assert E / (1 - 2 * nu) == pytest.approx(150.0 / (1 - 2 * 0.40), rel=5e-3)
    assert not data["trusted"] and "nu[inner]" in data["parameter_std"]
    assert abs(data["correlations"]["ln E[inner] ~ nu[inner]"]) > 0.98
    assert any("correlated" in w for w in data["warnings"]), data["warnings"]
    if MPI.COMM_WORLD.rank == 0:
        printed = capsys.readouterr().out
        assert "nu[inner] = " in printed and "WARNING" in printed


@pytest.mark.parametrize("value, message", [("nu", "expected NAME:SUBDOMAIN"),
                                            ("nu:liver", "unknown subdomain 'liver'"),
                                            ("zeta:inner", "'zeta' is not a parameter")])
def test_cli_bad_estimate_parameter_writes_nothing(sphere_msh, shared_tmp, capsys, value,
                                                   message):
    scene = _spheres_toml(shared_tmp / "s.toml", sphere_msh(0.8))
    out = shared_tmp / "never"
    assert cli.main(["estimate", str(scene), "-o", str(out), "--synthetic-inward", "0.75",
                     "--true-E", "inner=150", "--estimate-parameter", value]) == 2
    assert not MPI.COMM_WORLD.bcast(out.exists() if MPI.COMM_WORLD.rank == 0 else None)
    if MPI.COMM_WORLD.rank == 0:
        printed = capsys.readouterr().out
        assert "femreg: error:" in printed and message in printed, printed


def test_laplace_beltrami_force_basis_through_the_optimizer(box_mesh, box_scene):
    """force_basis='laplace-beltrami': the box's top layer E from exact pressure targets
    (a uniform pressure lies in the span of the first eigenfunctions: the constant), from E
    3x too low, within 0.5 %."""
    scene = _box(box_scene, E_TRUE, 0.3)
    targets = synthetic_targets(scene, box_mesh, E_true={"top": E_TRUE}, pressure=1.0)
    fp = ForwardProblem(_box(box_scene, 10.0, 0.3), box_mesh)
    rf = ReducedFunctional(fp, targets)
    res = estimate(rf, EstimateOptions(force_basis="laplace-beltrami", force_modes=16))
    assert res.reason == "converged", res.warnings
    assert res.E["top"] == pytest.approx(E_TRUE, rel=5e-3)
    assert res.lnE_std is not None and res.lnE_std["top"] < 0.05
    fp.destroy()
