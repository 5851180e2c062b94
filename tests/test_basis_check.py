"""The basis check (``EstimateOptions(basis_check=True)``, ``--basis-check``): E estimated
again with a richer force basis from the answer, and a warning when it moves by more than
``BASIS_CHECK_STDS`` standard deviations — the basis, not the data, deciding E, a model
error the standard deviation (from the residuals' size) does not contain. A bent tube
failing it: tests/test_tube.py."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import math

import pytest

from femreg_fenicsx import SceneError
from femreg_fenicsx.experiments import table1_case
from femreg_fenicsx.optimizer import (BASIS_CHECK_STDS, EstimateOptions, basis_warnings,
                                      richer_basis)


def test_richer_basis_contains_the_first():
    """Polynomial degree + 2; Laplace–Beltrami (⌊√k⌋ + 2)² modes (25 → 49, 10 → 25); no
    nested checks; nodal forces refused."""
    assert richer_basis(EstimateOptions(force_basis="polynomial")).force_degree == 6
    lb = richer_basis(EstimateOptions(force_basis="laplace-beltrami", force_modes=25,
                                      basis_check=True))
    assert lb.force_modes == 49 and not lb.basis_check and not lb.check_start
    assert richer_basis(EstimateOptions(force_basis="laplace-beltrami",
                                        force_modes=10)).force_modes == 25
    with pytest.raises(SceneError, match=r"basis_check = True needs a force basis"):
        EstimateOptions(basis_check=True)


def test_basis_check_warnings():
    """More than BASIS_CHECK_STDS standard deviations warns, naming both E and the basis;
    without a std, more than 5 %."""
    check = {"richer": "polynomial d=6", "E": {"core": 61.36}, "ln_change": {"core": -0.5078},
             "in_std": {"core": 9.45}}
    w = basis_warnings(check)
    assert len(w) == 1 and "101.9" in w[0] and "61.36" in w[0] and "9.4 standard" in w[0]
    check["in_std"]["core"] = BASIS_CHECK_STDS * 0.99
    assert basis_warnings(check) == []
    check["in_std"]["core"] = None
    check["ln_change"]["core"] = math.log(1.04)
    assert basis_warnings(check) == []
    check["ln_change"]["core"] = math.log(1.06)
    assert "+6 %" in basis_warnings(check)[0]


def test_exact_table1_case_passes_its_basis_check(sphere_mesh):
    """Table 1's load is in the polynomial basis: degree 6 moves E by about a standard
    deviation (measured 1.2 at h 0.8), and the answer stays trusted."""
    md = sphere_mesh(0.8)
    _, res, rf = table1_case(md, true_E=150.0, initial_E=200.0, mesh_size=0.8,
                             options=EstimateOptions(force_basis="polynomial",
                                                     basis_check=True))
    rf.fp.destroy()
    bc = res.basis_check
    assert bc["richer"] == "polynomial d=6" and bc["reason"] == "converged"
    assert bc["in_std"]["inner"] < BASIS_CHECK_STDS
    assert abs(bc["E"]["inner"] / 150.0 - 1.0) < 1e-3
    assert res.trusted, res.warnings
