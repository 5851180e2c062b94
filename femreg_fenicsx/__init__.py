"""femreg_fenicsx: physics-based nonrigid registration with joint estimation of E and F.

The pipeline, one module each: scene → mesh → forms → forward → misfit → optimizer → report.
``compat`` is imported first: the PyPI DOLFINx wheel must be initialised before petsc4py.
"""

from femreg_fenicsx import compat  # noqa: I001  (must come first)
from femreg_fenicsx.analytic import CompositeSphere
from femreg_fenicsx.exceptions import FemregError, LoadError, SceneError, SolverError, TargetError
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.mesh import MeshData, two_spheres, two_spheres_scene
from femreg_fenicsx.scene import Boundary, MeshSpec, Scene, Subdomain

__version__ = "0.1.0"

__all__ = [
    "Boundary",
    "CompositeSphere",
    "FemregError",
    "ForwardProblem",
    "LoadError",
    "MeshData",
    "MeshSpec",
    "Scene",
    "SceneError",
    "SolverError",
    "Subdomain",
    "TargetError",
    "__version__",
    "compat",
    "two_spheres",
    "two_spheres_scene",
]
