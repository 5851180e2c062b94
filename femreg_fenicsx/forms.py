"""UFL forms of the elasticity problem.

A constitutive law is one function ``law(eps, E, nu) -> sigma`` returning UFL; the stiffness
form and its sensitivity to E come from it with ``ufl.derivative``. E and ν are piecewise
constant (DG0) coefficients set from the scene, so changing E never recompiles a form.

Because the stress is linear in E, ``K(E) = Σ_j E_j K_j`` where ``K_j`` is the assembled
sensitivity form ``∂a/∂E`` in the direction of the indicator χ_j of subdomain j.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import dolfinx
import numpy as np
import ufl

from femreg_fenicsx import compat
from femreg_fenicsx.scene import Subdomain

__all__ = ["ConstitutiveLaw", "ElasticityForms", "elasticity_forms", "epsilon",
           "isotropic_stress", "pressure_form", "set_piecewise"]

ConstitutiveLaw = Callable[[ufl.core.expr.Expr, ufl.core.expr.Expr, ufl.core.expr.Expr],
                           ufl.core.expr.Expr]


def epsilon(u: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
    """Small-strain tensor sym(grad u)."""
    return ufl.sym(ufl.grad(u))


def isotropic_stress(eps: ufl.core.expr.Expr, E: ufl.core.expr.Expr,
                     nu: ufl.core.expr.Expr) -> ufl.core.expr.Expr:
    """Isotropic linear elasticity: σ = 2μ ε + λ tr(ε) I with Lamé parameters from (E, ν)."""
    mu = E / (2 * (1 + nu))
    lmbda = E * nu / ((1 + nu) * (1 - 2 * nu))
    return 2 * mu * eps + lmbda * ufl.tr(eps) * ufl.Identity(eps.ufl_shape[0])


@dataclasses.dataclass
class ElasticityForms:
    """UFL forms and their DG0 coefficients.

    Attributes:
        V: Displacement space.
        E, nu: DG0 Young's modulus and Poisson ratio.
        chi: DG0 direction of the E-sensitivity (set to a subdomain indicator).
        a: Stiffness form a(u, v; E, ν).
        dadE: ∂a/∂E in the direction ``chi``: assembled with χ_j it is K_j.
    """

    V: dolfinx.fem.FunctionSpace
    E: dolfinx.fem.Function
    nu: dolfinx.fem.Function
    chi: dolfinx.fem.Function
    a: ufl.Form
    dadE: ufl.Form


def set_piecewise(f: dolfinx.fem.Function, cell_tags: dolfinx.mesh.MeshTags,
                  values: dict[int, float], default: float = 0.0) -> None:
    """Set a DG0 function to ``values[tag]`` on the cells of each tag (not collective)."""
    arr = f.x.array
    arr[:] = default
    dofs = compat.dofmap_array(f.function_space)[:, 0]
    for tag, val in values.items():
        cells = cell_tags.indices[cell_tags.values == tag]
        arr[dofs[cells]] = val
    f.x.scatter_forward()


def elasticity_forms(V: dolfinx.fem.FunctionSpace, cell_tags: dolfinx.mesh.MeshTags,
                     subdomains: Sequence[Subdomain], *,
                     law: ConstitutiveLaw = isotropic_stress) -> ElasticityForms:
    """Stiffness form and its E-sensitivity for a scene's subdomains (not collective)."""
    msh = V.mesh
    Q = compat.scalar_space(msh, "DG", 0)
    E = dolfinx.fem.Function(Q, name="E")
    nu = dolfinx.fem.Function(Q, name="nu")
    chi = dolfinx.fem.Function(Q, name="chi")
    set_piecewise(E, cell_tags, {s.tag: s.E for s in subdomains})
    set_piecewise(nu, cell_tags, {s.tag: s.nu for s in subdomains})
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    a = ufl.inner(law(epsilon(u), E, nu), epsilon(v)) * ufl.dx
    dadE = ufl.derivative(a, E, chi)
    return ElasticityForms(V=V, E=E, nu=nu, chi=chi, a=a, dadE=dadE)


def pressure_form(V: dolfinx.fem.FunctionSpace, facet_tags: dolfinx.mesh.MeshTags,
                  tags: Sequence[int], pressure: float) -> ufl.Form:
    """Consistent load of a uniform pressure on exterior facets: -p ∫ n·v ds (not collective)."""
    msh = V.mesh
    ds = ufl.Measure("ds", domain=msh, subdomain_data=facet_tags)
    n = ufl.FacetNormal(msh)
    v = ufl.TestFunction(V)
    p = dolfinx.fem.Constant(msh, np.float64(pressure))
    measure = sum((ds(int(t)) for t in tags[1:]), ds(int(tags[0])))
    return -p * ufl.dot(n, v) * measure
