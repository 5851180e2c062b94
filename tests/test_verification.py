"""Verification against the analytic composite sphere: observed convergence order.

Error measure: |mean over the surface vertices of (u·x/|x| − u_exact(|x|))| at r = 3 and
r = 3.75. Mesh sizes 0.45, 0.34, 0.25 (at h ≥ 0.5 the 0.75-thick shell is one element thick
and the error sits on a pre-asymptotic plateau). Each mesh is built once and serves both E
ratios and both loads.
"""

import femreg_fenicsx  # noqa: F401, I001

import numpy as np
import pytest

from femreg_fenicsx import CompositeSphere, ForwardProblem
from femreg_fenicsx import mesh as meshmod

SIZES = (0.45, 0.34, 0.25)
E_OUTER, NU_INNER, NU_OUTER = 10.0, 0.40, 0.35
E_INNERS = (100.0, 1000.0)  # ratios 10 and 100
SURFACES = (("inner_surface", 3.0), ("outer_surface", 3.75))
MIN_ORDER = 1.8


def inward(x):
    return -0.75 * x / np.linalg.norm(x, axis=0)


def surface_errors(fp, u, exact) -> dict[str, float]:
    out = {}
    for name, _ in SURFACES:
        s = fp.surfaces[name]
        d = fp.surface_displacement(u, name)
        r = np.linalg.norm(s.coords, axis=1)
        ur = np.sum(d * s.coords, axis=1) / r
        out[name] = float(abs(np.mean(ur - exact.radial_displacement(r))))
    return out


def run_all(sphere_mesh, load: str) -> dict:
    """errors[(E_inner, surface)] = [error at each h]; one ForwardProblem per mesh."""
    errors: dict = {}
    for h in SIZES:
        md = sphere_mesh(h)
        fp = ForwardProblem(meshmod.two_spheres_scene(E_inner=E_INNERS[0], mesh_size=h), md)
        for E_in in E_INNERS:
            fp.set_E({"inner": E_in})
            if load == "pressure":
                exact = CompositeSphere(E_in, NU_INNER, E_OUTER, NU_OUTER, pressure=1.0)
                u = fp.solve_forces(fp.pressure_forces(1.0))
            else:
                exact = CompositeSphere(E_in, NU_INNER, E_OUTER, NU_OUTER, u_outer=-0.75)
                u, _ = fp.solve_prescribed({"outer_surface": inward})
            for name, err in surface_errors(fp, u, exact).items():
                errors.setdefault((E_in, name), []).append(err)
            u.destroy()
        fp.destroy()
    return errors


@pytest.fixture(scope="module")
def pressure_errors(sphere_mesh):
    return run_all(sphere_mesh, "pressure")


@pytest.fixture(scope="module")
def prescribed_errors(sphere_mesh):
    return run_all(sphere_mesh, "prescribed")


def observed_order(errors) -> float:
    """Least-squares slope of log(error) against log(h)."""
    return float(np.polyfit(np.log(SIZES), np.log(errors), 1)[0])


@pytest.mark.parametrize("surface, R", SURFACES)
@pytest.mark.parametrize("E_inner", E_INNERS)
def test_pressure_convergence_order(pressure_errors, E_inner, surface, R):
    errs = pressure_errors[(E_inner, surface)]
    exact = CompositeSphere(E_inner, NU_INNER, E_OUTER, NU_OUTER, pressure=1.0)
    u_R = abs(float(exact.radial_displacement(R)))
    order = observed_order(errs)
    assert order >= MIN_ORDER, (errs, order)
    assert errs[-1] < errs[0]
    assert errs[-1] <= 0.01 * u_R  # finest mesh: below 1 % of the exact radial displacement


@pytest.mark.parametrize("E_inner", E_INNERS)
def test_prescribed_convergence_order(prescribed_errors, E_inner):
    inner = prescribed_errors[(E_inner, "inner_surface")]
    outer = prescribed_errors[(E_inner, "outer_surface")]
    # on r = 3.75 the prescribed value is interpolated at the vertices: exact
    assert max(outer) < 1e-12, outer
    order = observed_order(inner)
    assert order >= MIN_ORDER, (inner, order)
    exact = CompositeSphere(E_inner, NU_INNER, E_OUTER, NU_OUTER, u_outer=-0.75)
    assert inner[-1] <= 0.01 * abs(float(exact.radial_displacement(3.0)))


def test_analytic_solution_satisfies_its_conditions():
    """The reference itself: continuity at r = a, the outer condition at r = b."""
    for E_in in E_INNERS:
        for kw in ({"pressure": 1.0}, {"u_outer": -0.75}):
            ex = CompositeSphere(E_in, NU_INNER, E_OUTER, NU_OUTER, **kw)
            A, B, C = ex.coefficients
            a, b = ex.a, ex.b
            assert A * a == pytest.approx(B * a + C / a**2, rel=1e-13)
            k1 = E_in / (3 * (1 - 2 * NU_INNER))
            k2 = E_OUTER / (3 * (1 - 2 * NU_OUTER))
            m2 = E_OUTER / (2 * (1 + NU_OUTER))
            assert 3 * k1 * A == pytest.approx(3 * k2 * B - 4 * m2 * C / a**3, rel=1e-12)
            if "pressure" in kw:
                assert 3 * k2 * B - 4 * m2 * C / b**3 == pytest.approx(-1.0, rel=1e-12)
            else:
                assert float(ex.radial_displacement(b)) == pytest.approx(-0.75, rel=1e-13)
            r = np.array([0.5, 1.5, 3.0, 3.5])
            np.testing.assert_allclose(ex.displacement(np.stack([r, 0 * r, 0 * r], 1))[:, 0],
                                       ex.radial_displacement(r), rtol=1e-14)
    # a homogeneous sphere under pressure p: u_r = -p r / (3κ)
    ex = CompositeSphere(5.0, 0.3, 5.0, 0.3, pressure=2.0)
    kappa = 5.0 / (3 * (1 - 0.6))
    np.testing.assert_allclose(ex.radial_displacement(np.array([1.0, 3.0, 3.75])),
                               -2.0 * np.array([1.0, 3.0, 3.75]) / (3 * kappa), rtol=1e-12)


def test_radial_displacement_at_centre_without_warning():
    import warnings  # noqa: PLC0415

    ex = CompositeSphere(100.0, NU_INNER, E_OUTER, NU_OUTER, pressure=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert float(ex.radial_displacement(0.0)) == 0.0
        assert np.all(ex.displacement(np.zeros((1, 3))) == 0.0)
