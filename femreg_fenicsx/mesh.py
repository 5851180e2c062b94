"""Meshes of scenes: gmsh builders (built on rank 0, distributed), ``.msh`` I/O, tag checks.

Builders return a gmsh model on rank 0 with physical groups; :func:`build` turns it into a
distributed DOLFINx mesh with cell and facet tags. Meshes are saved as gmsh ``.msh`` files,
which every supported DOLFINx reads back with their tags, so a scene file in ``meshes/``
sits beside its geometry.
"""

from __future__ import annotations

from mpi4py import MPI

import dataclasses
import logging
import math
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import dolfinx
import gmsh
import numpy as np

from femreg_fenicsx import compat
from femreg_fenicsx.collective import collective
from femreg_fenicsx.exceptions import FemregError, SceneError
from femreg_fenicsx.scene import Boundary, MeshSpec, Scene, Subdomain

__all__ = ["BUILDERS", "COOK_CORNERS", "MeshData", "build", "cached_msh", "check_gmsh_model",
           "check_tags", "cook_membrane_scene", "curved_tube_scene", "for_scene",
           "hollow_sphere_scene",
           "layered_box_scene", "load", "two_spheres", "two_spheres_scene", "write_msh",
           "PELVIS", "PELVIS_CELL_TAGS", "PELVIS_FACET_TAGS", "PELVIS_NU", "PelvisGeometry",
           "pelvis_phantom_scene"]

log = logging.getLogger(__name__)


@dataclasses.dataclass
class MeshData:
    """A distributed mesh with its cell and facet tags."""

    mesh: dolfinx.mesh.Mesh
    cell_tags: Any
    facet_tags: Any

    @property
    def comm(self) -> MPI.Comm:
        return self.mesh.comm


# --- builders (gmsh, rank 0 only) -------------------------------------------------------------

def _two_spheres_model(inner_radius: float = 3.0, outer_radius: float = 3.75,
                       mesh_size: float = 0.5, inner_tag: int = 1, outer_tag: int = 2,
                       interface_tag: int = 3, surface_tag: int = 4) -> None:
    """Two concentric spheres, fragmented so the interface is conforming (current gmsh model)."""
    if not 0 < inner_radius < outer_radius:
        raise SceneError(f"two_spheres: need 0 < inner_radius < outer_radius, "
                         f"got {inner_radius}, {outer_radius}")
    if not mesh_size > 0:
        raise SceneError(f"two_spheres: mesh_size = {mesh_size} must be > 0")
    occ = gmsh.model.occ
    outer = occ.addSphere(0, 0, 0, outer_radius)
    inner = occ.addSphere(0, 0, 0, inner_radius)
    occ.fragment([(3, outer)], [(3, inner)])
    occ.synchronize()

    def radius(e: tuple[int, int]) -> float:  # half the bounding-box width
        x0, y0, z0, x1, y1, z1 = gmsh.model.getBoundingBox(*e)
        return 0.5 * (x1 - x0)

    vols = sorted(gmsh.model.getEntities(3), key=radius)
    core, shell = vols[0][1], vols[1][1]
    surfs = gmsh.model.getEntities(2)

    iface = min(surfs, key=radius)[1]
    outer_s = max(surfs, key=radius)[1]
    gmsh.model.addPhysicalGroup(3, [core], inner_tag)
    gmsh.model.setPhysicalName(3, inner_tag, "inner")
    gmsh.model.addPhysicalGroup(3, [shell], outer_tag)
    gmsh.model.setPhysicalName(3, outer_tag, "outer")
    gmsh.model.addPhysicalGroup(2, [iface], interface_tag)
    gmsh.model.setPhysicalName(2, interface_tag, "inner_surface")
    gmsh.model.addPhysicalGroup(2, [outer_s], surface_tag)
    gmsh.model.setPhysicalName(2, surface_tag, "outer_surface")
    gmsh.option.setNumber("Mesh.CharacteristicLengthMin", mesh_size)
    gmsh.option.setNumber("Mesh.CharacteristicLengthMax", mesh_size)
    gmsh.option.setNumber("Mesh.CharacteristicLengthFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay: deterministic
    gmsh.option.setNumber("Mesh.Optimize", 1)
    gmsh.model.mesh.generate(3)


def _layered_box_model(length: float = 4.0, width: float = 4.0, height: float = 2.0,
                       interface_height: float = 1.0, mesh_size: float = 0.5) -> None:
    """A box of two layers (bottom tag 1, top tag 2) — a scene with a fixed boundary.

    Facet tags: 3 interface, 4 top face, 5 bottom face, 6 sides.
    """
    if not 0 < interface_height < height or min(length, width) <= 0:
        raise SceneError(f"layered_box: need 0 < interface_height < height and positive sizes, "
                         f"got {length}, {width}, {height}, {interface_height}")
    if not mesh_size > 0:
        raise SceneError(f"layered_box: mesh_size = {mesh_size} must be > 0")
    occ = gmsh.model.occ
    lower = occ.addBox(0, 0, 0, length, width, interface_height)
    upper = occ.addBox(0, 0, interface_height, length, width, height - interface_height)
    occ.fragment([(3, lower)], [(3, upper)])
    occ.synchronize()
    tol = 1e-4 * height  # OCC pads bounding boxes by ~1e-7
    vols = sorted(gmsh.model.getEntities(3), key=lambda e: occ.getCenterOfMass(*e)[2])
    groups: dict[int, list[int]] = {3: [], 4: [], 5: [], 6: []}
    for _, s in gmsh.model.getEntities(2):
        x0, y0, z0, x1, y1, z1 = gmsh.model.getBoundingBox(2, s)
        if abs(z1 - z0) < tol:
            z = 0.5 * (z0 + z1)
            key = 5 if abs(z) < tol else (4 if abs(z - height) < tol else 3)
        else:
            key = 6
        groups[key].append(s)
    gmsh.model.addPhysicalGroup(3, [vols[0][1]], 1)
    gmsh.model.addPhysicalGroup(3, [vols[1][1]], 2)
    for tag, ents in groups.items():
        gmsh.model.addPhysicalGroup(2, ents, tag)
    gmsh.option.setNumber("Mesh.CharacteristicLengthMin", mesh_size)
    gmsh.option.setNumber("Mesh.CharacteristicLengthMax", mesh_size)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)
    gmsh.model.mesh.generate(3)


def _mesh_options(mesh_size: float) -> None:
    """Uniform size, no curvature refinement, deterministic Delaunay (as for two_spheres)."""
    gmsh.option.setNumber("Mesh.CharacteristicLengthMin", mesh_size)
    gmsh.option.setNumber("Mesh.CharacteristicLengthMax", mesh_size)
    gmsh.option.setNumber("Mesh.CharacteristicLengthFromCurvature", 0)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay: deterministic
    gmsh.option.setNumber("Mesh.Optimize", 1)


def _check_size(builder: str, key: str, value: Any) -> float:
    """``value`` as a float if it is a finite number > 0, else SceneError naming it."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value) or not value > 0:
        raise SceneError(f"{builder}: {key} = {value!r} must be a finite number > 0")
    return float(value)


def _hollow_sphere_model(inner_radius: float = 1.0, outer_radius: float = 2.0,
                         mesh_size: float = 0.25) -> None:
    """A thick hollow sphere (current gmsh model), the locking benchmark of
    :class:`femreg_fenicsx.analytic.HollowSphere`.

    Volume tag 1 ``"wall"``; facet tags 2 ``"inner_wall"`` (r = inner_radius) and 3
    ``"outer_wall"`` (r = outer_radius). Vertices lie on the spheres, so a mesh of size h
    misses the volume by O(h²) (inscribed facets).
    """
    a = _check_size("hollow_sphere", "inner_radius", inner_radius)
    b = _check_size("hollow_sphere", "outer_radius", outer_radius)
    h = _check_size("hollow_sphere", "mesh_size", mesh_size)
    if not a < b:
        raise SceneError(f"hollow_sphere: need inner_radius < outer_radius, got {a}, {b}")
    occ = gmsh.model.occ
    outer = occ.addSphere(0, 0, 0, b)
    inner = occ.addSphere(0, 0, 0, a)
    occ.cut([(3, outer)], [(3, inner)])
    occ.synchronize()
    vols = gmsh.model.getEntities(3)
    surfs = gmsh.model.getEntities(2)
    if len(vols) != 1 or len(surfs) != 2:
        raise SceneError(f"hollow_sphere: gmsh made {len(vols)} volume(s) and {len(surfs)} "
                         "surface(s), expected 1 and 2")

    def radius(e: tuple[int, int]) -> float:  # half the bounding-box width
        x0, y0, z0, x1, y1, z1 = gmsh.model.getBoundingBox(*e)
        return 0.5 * (x1 - x0)

    inner_s, outer_s = (e[1] for e in sorted(surfs, key=radius))
    gmsh.model.addPhysicalGroup(3, [vols[0][1]], 1)
    gmsh.model.setPhysicalName(3, 1, "wall")
    gmsh.model.addPhysicalGroup(2, [inner_s], 2)
    gmsh.model.setPhysicalName(2, 2, "inner_wall")
    gmsh.model.addPhysicalGroup(2, [outer_s], 3)
    gmsh.model.setPhysicalName(2, 3, "outer_wall")
    _mesh_options(h)
    gmsh.model.mesh.generate(3)


def _curved_capsule(bend_radius: float, radius: float, angle: float) -> int:
    """An OCC torus segment about the z axis (centre line the circle of radius
    ``bend_radius`` in z = 0, from polar angle −angle/2 to angle/2) with a half-sphere cap
    at each end, fused: a bent capsule with a smooth (tangent-continuous) surface."""
    occ = gmsh.model.occ
    torus = occ.addTorus(0.0, 0.0, 0.0, bend_radius, radius, angle=angle)
    occ.rotate([(3, torus)], 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -0.5 * angle)
    caps = [(3, occ.addSphere(bend_radius * math.cos(a), bend_radius * math.sin(a), 0.0, radius))
            for a in (-0.5 * angle, 0.5 * angle)]
    fused, _ = occ.fuse([(3, torus)], caps)
    if len(fused) != 1:
        raise SceneError(f"curved_tube: fusing a torus segment and its caps gave {len(fused)} "
                         "volumes, expected 1")
    return fused[0][1]


def _curved_tube_model(bend_radius: float = 5.0, outer_radius: float = 1.25,
                       core_radius: float = 0.75, angle_deg: float = 120.0,
                       core_angle_deg: float = 90.0, mesh_size: float = 0.4) -> None:
    """A bent tube with a core (current gmsh model): a long curved organ (a rectum-like
    shape) for force bases on surfaces that global polynomials fit poorly.

    The sheath is a bent capsule — a torus segment of tube radius ``outer_radius`` whose
    centre line is an arc of radius ``bend_radius`` about the z axis in z = 0, spanning
    ``angle_deg`` about the +x axis, with half-sphere end caps; the core a shorter
    (``core_angle_deg``) and thinner (``core_radius``) one inside it, fragmented so the
    interface is conforming. Both surfaces are smooth (no edges), as an organ's.

    Volume tags 1 ``"core"`` and 2 ``"sheath"``; facet tags 3 ``"core_surface"`` (the
    interface) and 4 ``"outer_surface"``.
    """
    R = _check_size("curved_tube", "bend_radius", bend_radius)
    b = _check_size("curved_tube", "outer_radius", outer_radius)
    a = _check_size("curved_tube", "core_radius", core_radius)
    h = _check_size("curved_tube", "mesh_size", mesh_size)
    t = math.radians(_check_size("curved_tube", "angle_deg", angle_deg))
    tc = math.radians(_check_size("curved_tube", "core_angle_deg", core_angle_deg))
    if not a < b < R:
        raise SceneError(f"curved_tube: need core_radius < outer_radius < bend_radius, got "
                         f"{a}, {b}, {R}")
    # (each capsule is the set of points within its radius of its arc, so the core lies
    # inside the sheath, a wall of outer_radius − core_radius all round)
    if not tc <= t:
        raise SceneError(f"curved_tube: need core_angle_deg <= angle_deg, got "
                         f"{core_angle_deg}, {angle_deg}")
    if not 2.0 * R * math.sin(0.5 * (2.0 * math.pi - t)) > 2.0 * b or t >= 2.0 * math.pi:
        raise SceneError(f"curved_tube: angle_deg = {angle_deg} brings the tube's ends "
                         f"within 2 outer_radius = {2 * b} of each other")
    occ = gmsh.model.occ
    sheath = _curved_capsule(R, b, t)
    core = _curved_capsule(R, a, tc)
    occ.fragment([(3, sheath)], [(3, core)])
    occ.synchronize()
    vols = gmsh.model.getEntities(3)
    if len(vols) != 2:
        raise SceneError(f"curved_tube: gmsh made {len(vols)} volumes, expected 2")
    masses = {tag: occ.getMass(3, tag) for _, tag in vols}
    core_v, sheath_v = sorted(masses, key=masses.get)
    core_s = [tag for _, tag in gmsh.model.getBoundary([(3, core_v)], oriented=False)]
    all_s = {tag for _, tag in gmsh.model.getBoundary([(3, sheath_v)], oriented=False)}
    outer_s = sorted(all_s - set(core_s))
    for dim, tags, tag, name in ((3, [core_v], 1, "core"), (3, [sheath_v], 2, "sheath"),
                                 (2, core_s, 3, "core_surface"),
                                 (2, outer_s, 4, "outer_surface")):
        gmsh.model.addPhysicalGroup(dim, tags, tag)
        gmsh.model.setPhysicalName(dim, tag, name)
    _mesh_options(h)
    gmsh.model.mesh.generate(3)


COOK_CORNERS: tuple[tuple[float, float], ...] = ((0.0, 0.0), (48.0, 44.0), (48.0, 60.0),
                                                 (0.0, 44.0))
"""Corners (x, y) of Cook's tapered panel, counter-clockwise; its area is 1440."""


def _cook_membrane_model(thickness: float = 1.0, mesh_size: float = 2.0) -> None:
    """Cook's membrane extruded in z (current gmsh model): the tapered panel with corners
    :data:`COOK_CORNERS`, 0 ≤ z ≤ thickness.

    Volume tag 1 ``"membrane"``; facet tags 2 ``"clamped"`` (the face x = 0), 3
    ``"loaded"`` (the face x = 48) and 4 ``"free"`` (the top and bottom faces and both
    z-faces). All faces are planar, so the mesh volume is exactly 1440 × thickness.
    """
    t = _check_size("cook_membrane", "thickness", thickness)
    h = _check_size("cook_membrane", "mesh_size", mesh_size)
    occ = gmsh.model.occ
    pts = [occ.addPoint(x, y, 0.0) for x, y in COOK_CORNERS]
    lines = [occ.addLine(pts[i], pts[(i + 1) % len(pts)]) for i in range(len(pts))]
    face = occ.addPlaneSurface([occ.addCurveLoop(lines)])
    occ.extrude([(2, face)], 0.0, 0.0, t)
    occ.synchronize()
    vols = gmsh.model.getEntities(3)
    if len(vols) != 1:
        raise SceneError(f"cook_membrane: gmsh made {len(vols)} volumes, expected 1")
    tol = 1e-6 * 48.0  # OCC pads bounding boxes by ~1e-7
    groups: dict[int, list[int]] = {2: [], 3: [], 4: []}
    for _, s in gmsh.model.getEntities(2):
        x0, _, _, x1, _, _ = gmsh.model.getBoundingBox(2, s)
        if x1 - x0 < tol and abs(x0) < tol:
            groups[2].append(s)
        elif x1 - x0 < tol and abs(x1 - 48.0) < tol:
            groups[3].append(s)
        else:
            groups[4].append(s)
    if len(groups[2]) != 1 or len(groups[3]) != 1 or len(groups[4]) != 4:
        raise SceneError(f"cook_membrane: could not classify the faces, got {groups}")
    gmsh.model.addPhysicalGroup(3, [vols[0][1]], 1)
    gmsh.model.setPhysicalName(3, 1, "membrane")
    for tag, name in ((2, "clamped"), (3, "loaded"), (4, "free")):
        gmsh.model.addPhysicalGroup(2, groups[tag], tag)
        gmsh.model.setPhysicalName(2, tag, name)
    _mesh_options(h)
    gmsh.model.mesh.generate(3)


# --- the pelvis phantom (paper section 4.2) ----------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PelvisGeometry:
    """Dimensions (cm) of the pelvis phantom; axes +x patient left, +y posterior, +z superior.

    Attributes:
        body_semi_axes: Semi-axes (x, y) of the elliptic-cylinder body contour.
        body_z: (bottom, top) of the body: the cylinder is cut to that height.
        prostate_center, prostate_semi_axes: The prostate ellipsoid (before the bladder and
            rectum are cut out of it: where they overlap it, the prostate gives way, so it
            shares its surface with the bladder neck and the rectal wall).
        bladder_center, bladder_semi_axes: Outer surface of the bladder wall.
        rectum_center, rectum_semi_axes, rectum_tilt: Outer surface of the rectal wall, an
            ellipsoid along z tilted by ``rectum_tilt`` degrees about x (its upper end
            posterior, the sacral curve).
        bone_center, bone_radii: The pelvic ring, a torus about the z axis (major, minor
            radius) a few cm around the organs.
    """

    body_semi_axes: tuple[float, float] = (18.0, 12.0)
    body_z: tuple[float, float] = (-8.0, 7.0)
    prostate_center: tuple[float, float, float] = (0.0, 1.0, -3.0)
    prostate_semi_axes: tuple[float, float, float] = (2.0, 1.5, 1.5)
    bladder_center: tuple[float, float, float] = (0.0, -0.2, 1.2)
    bladder_semi_axes: tuple[float, float, float] = (3.5, 2.8, 3.0)
    rectum_center: tuple[float, float, float] = (0.0, 3.7, -3.0)
    rectum_semi_axes: tuple[float, float, float] = (1.6, 1.4, 3.6)
    rectum_tilt: float = 20.0
    bone_center: tuple[float, float, float] = (0.0, 1.0, -1.5)
    bone_radii: tuple[float, float] = (8.5, 1.5)


PELVIS = PelvisGeometry()
"""The pelvis phantom's geometry (the ``pelvis_phantom`` builder's)."""

PELVIS_CELL_TAGS: dict[str, int] = {"tissue": 1, "prostate": 2, "bladder_wall": 3,
                                    "rectum_wall": 4}
"""Cell tags of the pelvis phantom: the walls get 3 and 4 only with ``separate_walls``
(otherwise their cells are tissue, tag 1)."""

PELVIS_FACET_TAGS: dict[str, int] = {"prostate": 2, "bladder": 3, "rectum": 4, "bone": 5,
                                     "bladder_cavity": 6, "rectum_cavity": 7, "body": 8}
"""Facet tags of the pelvis phantom: the label values of the phantom's label images (body:
one more than the largest), as :mod:`femreg_fenicsx.imaging.segment` numbers them."""

_PELVIS_HOLES = ("bone", "bladder_cavity", "rectum_cavity")
_PELVIS_MATERIALS = ("tissue", "prostate", "bladder", "rectum")  # label order: "first listed"


def _pelvis_facet_name(a: str, b: str | None) -> str:
    """The naming rule (CONVENTIONS) for a facet between regions a and b (None: outside):
    a hole's name; else ``body`` towards the outside; else the non-reference side's name
    (tissue is the reference); else the first in label order."""
    for side in (a, b):
        if side in _PELVIS_HOLES:
            return side
    if b is None:
        return "body"
    if (a == "tissue") != (b == "tissue"):
        return b if a == "tissue" else a
    return min(a, b, key=_PELVIS_MATERIALS.index)


def _occ_ellipsoid(center: tuple[float, float, float], semi: tuple[float, float, float],
                   tilt: float = 0.0) -> int:
    """An OCC ellipsoid (a dilated unit sphere), rotated by ``tilt`` degrees about the x axis
    through its centre (positive: its +z end towards +y). Returns the volume tag."""
    occ = gmsh.model.occ
    vol = occ.addSphere(*center, 1.0)
    occ.dilate([(3, vol)], *center, *semi)
    if tilt:
        occ.rotate([(3, vol)], *center, 1.0, 0.0, 0.0, -np.radians(tilt))
    return vol


def _pelvis_phantom_model(organ_size: float = 0.2, far_size: float = 2.5,
                          wall_thickness: float = 0.4, grading: float = 8.0,
                          bone_size: float = 1.0, wall_cells: float = 2.5,
                          separate_walls: bool = False) -> None:
    """The pelvis phantom of the paper's clinical case (section 4.2), current gmsh model.

    Geometry :data:`PELVIS` (cm; +x left, +y posterior, +z superior): an elliptic-cylinder
    body (36 × 24 cm, 15 cm high) of tissue; the prostate (≈ 4 × 3 × 3 cm); above it the
    bladder and behind it the rectum, hollow: a wall of ``wall_thickness`` around a cavity
    (the cavity ellipsoid's semi-axes are the wall's minus the thickness); the pelvic bone, a
    torus around them (≈ 2.5 cm away). The prostate touches the bladder neck and the rectal
    wall with conforming interfaces (OCC fragment). Bone and cavities are holes in the mesh.

    Volume tags (:data:`PELVIS_CELL_TAGS`): 1 ``"tissue"`` (with the bladder and rectal walls,
    which are tissue-like material), 2 ``"prostate"``; with ``separate_walls`` the walls are
    their own volumes 3 ``"bladder_wall"`` and 4 ``"rectum_wall"``. Facet tags
    (:data:`PELVIS_FACET_TAGS`), named by the rule of :func:`_pelvis_facet_name`:
    ``prostate`` (its whole surface, the patches shared with bladder and rectum included),
    ``bladder`` (the bladder wall's outer surface but the prostate's patch), ``rectum``
    (likewise), ``bone``, ``bladder_cavity``, ``rectum_cavity``, ``body`` (the outer
    contour).

    Mesh size (gmsh Distance/Threshold fields): ``organ_size`` within ``organ_size`` of every
    organ surface, growing linearly to ``far_size`` at ``grading`` cm from them; on the bone
    ``bone_size``; in the bladder and rectal walls at most ``wall_thickness / wall_cells``
    (a size of half the thickness still lets a few percent of the tetrahedra reach from the
    cavity to the outer surface; at 2.5 none did). The defaults give 0.2 cm on the organs,
    0.16 cm in the walls.
    """
    h = _check_size("pelvis_phantom", "organ_size", organ_size)
    H = _check_size("pelvis_phantom", "far_size", far_size)
    t = _check_size("pelvis_phantom", "wall_thickness", wall_thickness)
    d = _check_size("pelvis_phantom", "grading", grading)
    hb = _check_size("pelvis_phantom", "bone_size", bone_size)
    _check_size("pelvis_phantom", "wall_cells", wall_cells)
    if H < h:
        raise SceneError(f"pelvis_phantom: far_size = {H} must be >= organ_size = {h}")
    if not isinstance(separate_walls, bool):
        raise SceneError(f"pelvis_phantom: separate_walls = {separate_walls!r}, expected "
                         "true or false")
    g = PELVIS
    if not t <= min(*g.bladder_semi_axes, *g.rectum_semi_axes) - 0.5:
        raise SceneError(f"pelvis_phantom: wall_thickness = {t} cm leaves a cavity thinner "
                         "than 1 cm")
    occ = gmsh.model.occ
    z0, z1 = g.body_z
    ext = occ.extrude([(2, occ.addDisk(0.0, 0.0, z0, *g.body_semi_axes))], 0.0, 0.0, z1 - z0)
    body = next(tag for dim, tag in ext if dim == 3)
    bone = occ.addTorus(*g.bone_center, *g.bone_radii)
    bl_out = _occ_ellipsoid(g.bladder_center, g.bladder_semi_axes)
    bl_cav = _occ_ellipsoid(g.bladder_center, tuple(s - t for s in g.bladder_semi_axes))
    re_out = _occ_ellipsoid(g.rectum_center, g.rectum_semi_axes, g.rectum_tilt)
    re_cav = _occ_ellipsoid(g.rectum_center, tuple(s - t for s in g.rectum_semi_axes),
                            g.rectum_tilt)
    pro = _occ_ellipsoid(g.prostate_center, g.prostate_semi_axes)
    cut, _ = occ.cut([(3, pro)], [(3, bl_out), (3, re_out)], removeObject=True,
                     removeTool=False)
    tools = [(3, bone), (3, bl_out), (3, bl_cav), (3, re_out), (3, re_cav), *cut]
    _, children = occ.fragment([(3, body)], tools)
    occ.synchronize()
    kids = [{tag for _, tag in c} for c in children]
    regions: dict[int, str] = {}
    for v in kids[0]:
        regions[v] = "tissue"
    for v in kids[1]:
        regions[v] = "bone"
    for v in kids[2]:
        regions[v] = "bladder"
    for v in kids[4]:
        regions[v] = "rectum"
    for v in kids[3]:
        regions[v] = "bladder_cavity"
    for v in kids[5]:
        regions[v] = "rectum_cavity"
    for c in kids[6:]:
        for v in c:
            regions[v] = "prostate"
    organs = kids[2] | kids[4] | set().union(*kids[6:])
    overlap = (kids[2] & kids[4]) | (kids[2] & kids[5]) | (kids[3] & kids[4]) \
        | (set().union(*kids[6:]) & (kids[3] | kids[5])) | (kids[1] & organs)
    if overlap:
        raise SceneError(f"pelvis_phantom: organs overlap (volumes {sorted(overlap)}); "
                         "check PELVIS and wall_thickness")
    counts = {n: sum(1 for r in regions.values() if r == n) for n in set(regions.values())}
    if any(counts.get(n, 0) != 1 for n in (*_PELVIS_MATERIALS, *_PELVIS_HOLES)):
        raise SceneError(f"pelvis_phantom: expected one volume per region, got {counts}")
    # facets named by the regions on their two sides (before the holes are removed)
    facets: dict[str, list[int]] = {n: [] for n in PELVIS_FACET_TAGS}
    for _, s in gmsh.model.getEntities(2):
        up = [regions[int(v)] for v in gmsh.model.getAdjacencies(2, s)[0]]
        if len(up) not in (1, 2):
            raise SceneError(f"pelvis_phantom: surface {s} bounds {len(up)} volumes")
        facets[_pelvis_facet_name(up[0], up[1] if len(up) == 2 else None)].append(s)
    empty = [n for n, ss in facets.items() if not ss]
    if empty:
        raise SceneError(f"pelvis_phantom: no surface for boundaries {empty}")
    occ.remove([(3, v) for v, r in regions.items() if r in _PELVIS_HOLES])
    occ.synchronize()
    vol = {r: v for v, r in regions.items() if r not in _PELVIS_HOLES}
    groups = {"tissue": [vol["tissue"]], "prostate": [vol["prostate"]]}
    if separate_walls:
        groups.update(bladder_wall=[vol["bladder"]], rectum_wall=[vol["rectum"]])
    else:
        groups["tissue"] += [vol["bladder"], vol["rectum"]]
    for name, vols in groups.items():
        tag = PELVIS_CELL_TAGS[name]
        gmsh.model.addPhysicalGroup(3, vols, tag)
        gmsh.model.setPhysicalName(3, tag, name)
    for name, surfs in facets.items():
        tag = PELVIS_FACET_TAGS[name]
        gmsh.model.addPhysicalGroup(2, surfs, tag)
        gmsh.model.setPhysicalName(2, tag, name)
    # graded size: fine on the organs, coarse far away
    fld = gmsh.model.mesh.field
    organ = [s for n, ss in facets.items() if n not in ("bone", "body") for s in ss]
    cavities = facets["bladder_cavity"] + facets["rectum_cavity"]
    hw = min(h, t / wall_cells)
    fields = []
    for surfs, size_min, dist_min in ((organ, h, h), (facets["bone"], hb, 0.0),
                                      (cavities, hw, t)):
        dist = fld.add("Distance")
        _set_field_numbers(dist, ("SurfacesList", "FacesList"), surfs)
        thr = fld.add("Threshold")
        fld.setNumber(thr, "InField", dist)
        fld.setNumber(thr, "SizeMin", size_min)
        fld.setNumber(thr, "SizeMax", H)
        fld.setNumber(thr, "DistMin", dist_min)
        fld.setNumber(thr, "DistMax", d)
        fields.append(thr)
    both = fld.add("Min")
    fld.setNumbers(both, "FieldsList", fields)
    fld.setAsBackgroundMesh(both)
    for opt, val in (("Mesh.CharacteristicLengthFromPoints", 0),
                     ("Mesh.CharacteristicLengthFromCurvature", 0),
                     ("Mesh.CharacteristicLengthExtendFromBoundary", 0),
                     ("Mesh.CharacteristicLengthMin", 0.5 * min(h, hw)),
                     ("Mesh.CharacteristicLengthMax", H),
                     ("Mesh.Algorithm3D", 1),  # Delaunay: deterministic
                     ("Mesh.Optimize", 1)):
        gmsh.option.setNumber(opt, val)
    gmsh.model.mesh.generate(3)


def _set_field_numbers(field: int, names: tuple[str, ...], values: list[int]) -> None:
    """``setNumbers`` under the option's name of this gmsh (renamed across versions)."""
    for name in names:
        try:
            gmsh.model.mesh.field.setNumbers(field, name, list(values))
            return
        except Exception:  # noqa: BLE001, S112  (gmsh raises a bare Exception)
            continue
    raise SceneError(f"gmsh {gmsh.__version__}: none of the field options {names}")


BUILDERS: dict[str, Callable[..., None]] = {"two_spheres": _two_spheres_model,
                                            "layered_box": _layered_box_model,
                                            "hollow_sphere": _hollow_sphere_model,
                                            "cook_membrane": _cook_membrane_model,
                                            "curved_tube": _curved_tube_model,
                                            "pelvis_phantom": _pelvis_phantom_model}


def build(builder: str, comm: MPI.Comm, *, msh_file: Path | str | None = None,
          **params: Any) -> MeshData:
    """Run a gmsh builder on rank 0 of ``comm`` and distribute the mesh. Collective.

    Args:
        builder: Name in :data:`BUILDERS`.
        comm: Communicator of the mesh.
        msh_file: If given, the gmsh mesh is also written there (by rank 0).
        params: Builder keyword arguments.
    """
    if builder not in BUILDERS:
        raise SceneError(f"unknown mesh builder {builder!r}, expected one of {sorted(BUILDERS)}")
    order = _geometry_order(builder, params)
    try:
        with collective(comm, f"mesh builder {builder!r}"):
            if comm.rank == 0:
                _gmsh_start()
                gmsh.model.add(builder)
                _run_builder(builder, params, order)
                check_gmsh_model(f"mesh builder {builder!r}")
                if msh_file is not None:
                    _write_current(msh_file)
    except FemregError:
        _gmsh_stop(comm)
        raise
    return _distribute(comm)


def _geometry_order(builder: str, params: dict[str, Any]) -> int:
    """The ``geometry_order`` parameter every builder takes (popped from ``params``): 1,
    straight-sided tetrahedra (default), or 2, ten-node tetrahedra whose edges follow the
    CAD surfaces (curved spheres: no O(h²) facet error in the geometry, what P2 and P2-P1
    need to show their accuracy)."""
    order = params.pop("geometry_order", 1)
    if isinstance(order, bool) or order not in (1, 2):
        raise SceneError(f"mesh builder {builder!r}: geometry_order = {order!r}, expected 1 "
                         "(straight tetrahedra) or 2 (curved, ten-node)")
    return int(order)


def _run_builder(builder: str, params: dict[str, Any], order: int) -> None:
    """Build the current gmsh model (rank 0), raised to ``order``."""
    try:
        BUILDERS[builder](**params)
    except TypeError as e:  # unknown or missing builder parameters
        raise SceneError(f"mesh builder {builder!r}: {e}") from None
    if order > 1:
        gmsh.model.mesh.setOrder(order)
        _straighten_tangled()


_TET10_POINTS = [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0.5, 0, 0, 0.5, 0.5, 0, 0, 0.5, 0,
                 0, 0, 0.5, 0, 0.5, 0.5, 0.5, 0, 0.5, 0.25, 0.25, 0.25]


def _straighten_tangled(max_passes: int = 5) -> int:
    """Put the edge nodes of ten-node tetrahedra whose Jacobian changes sign back on their
    straight edges (current gmsh model, rank 0); returns how many cells were straightened.

    Curving boundary edges onto the CAD surface can tangle a thin cell beside them (measured:
    one cell of a hollow sphere at mesh size 0.25, which made a node's displacement 35 %
    off); gmsh's own high-order optimizer gave up on that mesh. A straightened cell only
    flattens the boundary locally (an O(h²) geometric error at one edge)."""
    total = 0
    for _ in range(max_passes):
        types, tags, enodes = gmsh.model.mesh.getElements(3)
        bad_nodes: list[np.ndarray] = []
        for etype, etags, nodes in zip(types, tags, enodes):
            if int(etype) != 11:
                continue
            _, det, _ = gmsh.model.mesh.getJacobians(11, _TET10_POINTS)
            det = np.asarray(det).reshape(len(etags), -1)
            bad = np.flatnonzero(np.any(det * np.sign(det[:, -1:]) <= 0, axis=1))
            if len(bad):
                bad_nodes.append(np.asarray(nodes, dtype=np.int64).reshape(-1, 10)[bad])
        if not bad_nodes:
            return total
        cells = np.concatenate(bad_nodes)
        total += len(cells)
        for cell in cells:
            corners = np.array([gmsh.model.mesh.getNode(int(t))[0] for t in cell[:4]])
            for t in cell[4:]:
                x = np.asarray(gmsh.model.mesh.getNode(int(t))[0])
                pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
                i, j = min(pairs, key=lambda p: np.linalg.norm(x - 0.5 * (corners[p[0]]
                                                                           + corners[p[1]])))
                gmsh.model.mesh.setNode(int(t), list(0.5 * (corners[i] + corners[j])), [])
        log.info("straightened %d tangled ten-node tetrahedra", len(cells))
    raise SceneError(f"curved (ten-node) mesh: tetrahedra still tangled after {max_passes} "
                     "straightening passes; use geometry_order = 1 or another mesh size")


def _gmsh_stop(comm: MPI.Comm) -> None:
    if comm.rank == 0:
        _gmsh_finalize()


def check_gmsh_model(where: str) -> None:
    """Refuse the current gmsh model (rank 0) unless DOLFINx can take all of it: linear
    tetrahedra only, every volume in exactly one physical volume, at least one physical
    volume, and every physical surface made of faces of those tetrahedra. (DOLFINx keeps only
    the cells of physical volumes, so a mesh written with Mesh.SaveAll would otherwise be
    solved on its tagged part alone, and DOLFINx 0.5.2's reader crashes on some untagged
    volumes.) Not collective: call it on rank 0 inside :func:`collective`."""
    vols = gmsh.model.getEntities(3)
    if not vols:
        raise SceneError(f"{where}: no volume (3D) mesh")
    groups3 = gmsh.model.getPhysicalGroups(3)
    if not groups3:
        raise SceneError(f"{where}: no physical volume groups: the subdomains must be gmsh "
                         "physical groups of dimension 3 (their tags are the scene's cell tags)")
    member: dict[int, list[int]] = {tag: [] for _, tag in vols}
    for _, g in groups3:
        for ent in gmsh.model.getEntitiesForPhysicalGroup(3, g):
            member[int(ent)].append(int(g))
    untagged = sorted(t for t, gs in member.items() if not gs)
    if untagged:
        raise SceneError(f"{where}: volume(s) {untagged} are in no physical volume group (e.g. "
                         "a mesh written with Mesh.SaveAll=1); tag every volume as a subdomain")
    multi = {t: gs for t, gs in member.items() if len(gs) > 1}
    if multi:
        raise SceneError(f"{where}: volume(s) in more than one physical volume group "
                         f"{dict(sorted(multi.items()))}; each cell must be in one subdomain")
    faces: set[tuple[int, ...]] = set()
    order: int | None = None
    for _, tag in vols:
        types, _, nodes = gmsh.model.mesh.getElements(3, tag)
        for etype, enodes in zip(types, nodes):
            if int(etype) not in _TET_TYPES or (order is not None and order != int(etype)):
                name = gmsh.model.mesh.getElementProperties(int(etype))[0]
                raise SceneError(f"{where}: volume {tag} has {name} elements; expected "
                                 "tetrahedra (4-node, or 10-node throughout)")
            order = int(etype)
            # corner nodes come first in gmsh's ordering
            T = np.asarray(enodes, dtype=np.int64).reshape(-1, _TET_TYPES[order])[:, :4]
            for a, b, c in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
                faces.update(map(tuple, np.sort(T[:, [a, b, c]], axis=1).tolist()))
    for _, g in gmsh.model.getPhysicalGroups(2):
        name = gmsh.model.getPhysicalName(2, g) or str(g)
        for ent in gmsh.model.getEntitiesForPhysicalGroup(2, g):
            types, _, nodes = gmsh.model.mesh.getElements(2, int(ent))
            for etype, enodes in zip(types, nodes):
                if int(etype) != _TRI_OF_TET[order]:
                    raise SceneError(f"{where}: physical surface {name!r} has elements of type "
                                     f"{int(etype)}; expected the triangles of its tetrahedra "
                                     f"(type {_TRI_OF_TET[order]})")
                nn = 3 if int(etype) == 2 else 6
                Tri = np.sort(np.asarray(enodes, dtype=np.int64).reshape(-1, nn)[:, :3], axis=1)
                off = sum(1 for t in map(tuple, Tri.tolist()) if t not in faces)
                if off:
                    raise SceneError(f"{where}: physical surface {name!r} has {off} triangle(s) "
                                     "that are no face of the volume mesh")


_TET_TYPES = {4: 4, 11: 10}  # gmsh element type → nodes: 4-node and 10-node tetrahedra
_TRI_OF_TET = {4: 2, 11: 9}  # their faces: 3-node and 6-node triangles


def _distribute(comm: MPI.Comm) -> MeshData:
    """The current gmsh model (on rank 0) as a distributed mesh; finalizes gmsh."""
    try:
        msh, ct, ft = compat.gmsh_model_to_mesh(gmsh.model if comm.rank == 0 else None, comm, 0)
    finally:
        if comm.rank == 0:
            _gmsh_finalize()
    return MeshData(msh, ct, ft)


def _write_current(path: Path | str) -> None:
    """Write the current gmsh model's mesh as MSH 4.1."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
    gmsh.write(str(path))


_gmsh_on = False  # whether this process initialized gmsh (gmsh 4.8 has no isInitialized)


def _gmsh_start() -> None:
    global _gmsh_on
    if not _gmsh_on:
        # gmsh >= 4.9 sets SIGINT to its default (Ctrl-C kills the process without a word):
        # keep Python's KeyboardInterrupt, which lets femreg say what it kept
        handler = signal.getsignal(signal.SIGINT)
        gmsh.initialize()
        if handler is not None:
            signal.signal(signal.SIGINT, handler)
        _gmsh_on = True
    gmsh.option.setNumber("General.Terminal", 0)


def _gmsh_finalize() -> None:
    global _gmsh_on
    if _gmsh_on:
        gmsh.finalize()
        _gmsh_on = False


def load(path: Path | str, comm: MPI.Comm) -> MeshData:
    """Read a gmsh ``.msh`` file (on rank 0) with its physical groups as tags, after checking
    that DOLFINx can take all of it (:func:`check_gmsh_model`). Collective."""
    path = Path(path)
    where = f"mesh file {str(path)!r}"
    try:
        with collective(comm, where):
            if comm.rank == 0:
                if not path.is_file():
                    raise SceneError(f"{where} does not exist" if not path.exists()
                                     else f"{where} is not a file")
                _gmsh_start()
                gmsh.model.add("from_file")
                try:
                    gmsh.merge(str(path))
                except Exception as err:  # gmsh raises a bare Exception
                    raise SceneError(f"{where}: gmsh cannot read it: {err}") from None
                check_gmsh_model(where)
                n = _straighten_tangled()  # a curved mesh from elsewhere may be tangled
                if n:
                    log.warning("%s: straightened %d tangled ten-node tetrahedra", where, n)
    except FemregError:
        _gmsh_stop(comm)
        raise
    return _distribute(comm)


def write_msh(builder: str, path: Path | str, **params: Any) -> Path:
    """Run a builder and only write its ``.msh`` file (serial, no DOLFINx mesh)."""
    path = Path(path)
    params = dict(params)
    order = _geometry_order(builder, params)
    _gmsh_start()
    try:
        gmsh.model.add(builder)
        _run_builder(builder, params, order)
        _write_current(path)
    finally:
        _gmsh_finalize()
    return path


def for_scene(scene: Scene, comm: MPI.Comm) -> MeshData:
    """The mesh of a scene (file or builder), with its tags checked. Collective."""
    if scene.mesh.file is not None:
        md = load(scene.mesh_path(), comm)
    else:
        md = build(scene.mesh.builder, comm, **dict(scene.mesh.params))
    check_tags(scene, md)
    return md


def check_tags(scene: Scene, md: MeshData) -> None:
    """Raise SceneError if a scene tag is absent from the mesh. Collective."""
    comm = md.comm
    cell_vals = set(np.unique(md.cell_tags.values).tolist())
    facet_vals = set(np.unique(md.facet_tags.values).tolist())
    cell_vals = set().union(*comm.allgather(cell_vals))
    facet_vals = set().union(*comm.allgather(facet_vals))
    for s in scene.subdomains:
        if s.tag not in cell_vals:
            raise SceneError(f"scene {scene.name!r}: subdomain {s.name!r} has tag {s.tag}, "
                             f"absent from the mesh (cell tags {sorted(cell_vals)})")
    for b in scene.boundaries:
        if b.tag not in facet_vals:
            raise SceneError(f"scene {scene.name!r}: boundary {b.name!r} has tag {b.tag}, "
                             f"absent from the mesh (facet tags {sorted(facet_vals)})")
    untagged = cell_vals - {s.tag for s in scene.subdomains}
    if untagged:
        raise SceneError(f"scene {scene.name!r}: mesh cell tags {sorted(untagged)} belong to "
                         "no subdomain")


# --- the paper's synthetic scene --------------------------------------------------------------

def two_spheres_scene(*, E_inner: float = 100.0, E_outer: float = 10.0, nu_inner: float = 0.40,
                      nu_outer: float = 0.35, inner_radius: float = 3.0,
                      outer_radius: float = 3.75, mesh_size: float = 0.5,
                      outer_role: str = "force", msh_file: str | None = None,
                      base_dir: Path | str = ".") -> Scene:
    """The paper's two concentric spheres (Fig. 2): outer E is the reference.

    Forces act on the outer surface (``outer_role``); both surfaces are moving surfaces.
    The mesh comes from the ``two_spheres`` builder, or from ``msh_file`` if given.
    """
    if msh_file is None:
        spec = MeshSpec(builder="two_spheres",
                        params={"inner_radius": inner_radius, "outer_radius": outer_radius,
                                "mesh_size": mesh_size})
    else:
        spec = MeshSpec(file=msh_file)
    return Scene(
        name="two_spheres",
        subdomains=(Subdomain(tag=1, name="inner", E=E_inner, nu=nu_inner),
                    Subdomain(tag=2, name="outer", E=E_outer, nu=nu_outer, reference=True)),
        boundaries=(Boundary(tag=3, name="inner_surface", role="free"),
                    Boundary(tag=4, name="outer_surface", role=outer_role)),
        mesh=spec, base_dir=base_dir)


def layered_box_scene(*, E_bottom: float = 10.0, E_top: float = 50.0, nu: float = 0.3,
                      mesh_size: float = 0.5, msh_file: str | None = None,
                      base_dir: Path | str = ".") -> Scene:
    """A two-layer box: bottom face fixed, top face loaded (force), bottom layer the
    reference; top face and interface are moving surfaces."""
    spec = (MeshSpec(builder="layered_box", params={"mesh_size": mesh_size})
            if msh_file is None else MeshSpec(file=msh_file))
    return Scene(
        name="layered_box",
        subdomains=(Subdomain(tag=1, name="bottom", E=E_bottom, nu=nu, reference=True),
                    Subdomain(tag=2, name="top", E=E_top, nu=nu)),
        boundaries=(Boundary(tag=3, name="interface", role="free"),
                    Boundary(tag=4, name="top_face", role="force"),
                    Boundary(tag=5, name="bottom_face", role="fixed", moving=False),
                    Boundary(tag=6, name="sides", role="free", moving=False)),
        mesh=spec, base_dir=base_dir)


def curved_tube_scene(*, E_core: float = 100.0, E_sheath: float = 10.0, nu_core: float = 0.40,
                      nu_sheath: float = 0.35, mesh_size: float = 0.4,
                      msh_file: str | None = None, base_dir: Path | str = ".",
                      **geometry: float) -> Scene:
    """A bent tube with a stiffer core (the ``curved_tube`` builder; ``geometry``: its
    bend_radius, outer_radius, core_radius, angle_deg, core_angle_deg): the two-sphere
    scene's roles on a long curved shape. The sheath's E is the reference; forces act on
    the outer surface; both surfaces are moving surfaces; floating (no fixed boundary)."""
    spec = (MeshSpec(builder="curved_tube", params={"mesh_size": mesh_size, **geometry})
            if msh_file is None else MeshSpec(file=msh_file))
    return Scene(
        name="curved_tube",
        subdomains=(Subdomain(tag=1, name="core", E=E_core, nu=nu_core),
                    Subdomain(tag=2, name="sheath", E=E_sheath, nu=nu_sheath, reference=True)),
        boundaries=(Boundary(tag=3, name="core_surface", role="free"),
                    Boundary(tag=4, name="outer_surface", role="force")),
        mesh=spec, base_dir=base_dir)


# --- verification scenes (locking benchmarks) --------------------------------------------------

def hollow_sphere_scene(*, E: float = 10.0, nu: float = 0.3, inner_radius: float = 1.0,
                        outer_radius: float = 2.0, mesh_size: float = 0.25,
                        msh_file: str | None = None, base_dir: Path | str = ".") -> Scene:
    """A thick hollow sphere under internal pressure, compared with
    :class:`femreg_fenicsx.analytic.HollowSphere` (Lamé; exact for any ν < 0.5).

    One subdomain, ``"wall"`` (tag 1), the reference. The inner surface ``"inner_wall"``
    (tag 2) is the force boundary — load it with
    ``ForwardProblem.pressure_forces(p, boundaries=["inner_wall"])``: positive pressure
    pushes against the domain's outward normal, which on the inner surface points to the
    centre, so p > 0 is an internal pressure p_i = p pushing the wall outward. The outer
    surface ``"outer_wall"`` (tag 3) is free. Both are moving surfaces. No boundary is fixed:
    the scene is floating, and the forward problem removes the rigid-body modes (3-2-1
    support); a uniform internal pressure is an equilibrated load.

    Args:
        E, nu: Material of the wall.
        inner_radius, outer_radius, mesh_size: Parameters of the ``hollow_sphere`` builder.
        msh_file: A ``.msh`` file to use instead of the builder.
        base_dir: Directory that a relative ``msh_file`` is resolved against.
    """
    spec = (MeshSpec(builder="hollow_sphere",
                     params={"inner_radius": inner_radius, "outer_radius": outer_radius,
                             "mesh_size": mesh_size})
            if msh_file is None else MeshSpec(file=msh_file))
    return Scene(
        name="hollow_sphere",
        subdomains=(Subdomain(tag=1, name="wall", E=E, nu=nu, reference=True),),
        boundaries=(Boundary(tag=2, name="inner_wall", role="force"),
                    Boundary(tag=3, name="outer_wall", role="free")),
        mesh=spec, base_dir=base_dir)


def cook_membrane_scene(*, E: float = 1.0, nu: float = 1.0 / 3.0, thickness: float = 1.0,
                        mesh_size: float = 2.0, msh_file: str | None = None,
                        base_dir: Path | str = ".") -> Scene:
    """Cook's membrane as a 3D slab: the tapered panel (:data:`COOK_CORNERS`) extruded to
    0 ≤ z ≤ ``thickness``; reference values in
    :data:`femreg_fenicsx.analytic.COOK_MEMBRANE_REFERENCE`.

    One subdomain, ``"membrane"`` (tag 1), the reference. Boundaries: ``"clamped"`` (tag 2,
    the face x = 0) fixed and not moving, as the bottom of :func:`layered_box_scene`;
    ``"loaded"`` (tag 3, the face x = 48) the force boundary, on which the benchmark puts a
    uniform shear traction in +y of total ``F`` (i.e. F / (16 · thickness) per unit area);
    ``"free"`` (tag 4: the top and bottom faces and both z-faces) traction free. Loaded and
    free faces are moving surfaces.

    Which 2D reference applies: the z-faces are traction free, so a thin slab (thickness 1
    against 48 × 60) approximates **plane stress** — compare with the ``"plane_stress"``
    entry (E = 1, ν = 1/3, F = 1: u_y(48, 52) = 23.97), up to the slab's own 3D effects
    (the clamped face also holds u_z). **Plane strain** (the ``"plane_strain…"`` entries,
    and every nearly incompressible test case) needs u_z = 0 on both z-faces with u_x, u_y
    free; the forward problem has only ``fixed`` boundaries, which hold all three
    components, so a plane-strain run is not possible with the roles available (a thick
    slab is neither state, and the plane-stress equivalent material E/(1−ν²), ν/(1−ν) has
    ν ≥ 0.5 for ν ≥ 1/3).

    Args:
        E, nu: Material of the membrane.
        thickness, mesh_size: Parameters of the ``cook_membrane`` builder.
        msh_file: A ``.msh`` file to use instead of the builder.
        base_dir: Directory that a relative ``msh_file`` is resolved against.
    """
    spec = (MeshSpec(builder="cook_membrane",
                     params={"thickness": thickness, "mesh_size": mesh_size})
            if msh_file is None else MeshSpec(file=msh_file))
    return Scene(
        name="cook_membrane",
        subdomains=(Subdomain(tag=1, name="membrane", E=E, nu=nu, reference=True),),
        boundaries=(Boundary(tag=2, name="clamped", role="fixed", moving=False),
                    Boundary(tag=3, name="loaded", role="force"),
                    Boundary(tag=4, name="free", role="free")),
        mesh=spec, base_dir=base_dir)


# --- the clinical case (paper section 4.2) -----------------------------------------------------

#: Poisson ratio of the pelvis phantom. The paper's section 4.2 does not state the ν of its
#: pelvis runs (its synthetic spheres use 0.40 and 0.35, Fig. 3); soft tissue is nearly
#: incompressible, but above LOCKING_NU = 0.45 P1 tetrahedra lock (the forward problem
#: warns), so the phantom takes 0.40, the paper's value for the stiff inclusion, everywhere.
PELVIS_NU = 0.4


def pelvis_phantom_scene(*, E_tissue: float = 10.0, E_prostate: float = 100.0,
                         nu: float = PELVIS_NU, organ_size: float = 0.2,
                         far_size: float = 2.5, wall_thickness: float = 0.4,
                         wall_cells: float = 2.5, separate_walls: bool = False,
                         msh_file: str | None = None,
                         base_dir: Path | str = ".") -> Scene:
    """The pelvis phantom (paper section 4.2, the ``pelvis_phantom`` builder): tissue (with
    the bladder and rectal walls) the reference, the prostate's E estimated (initial guess
    ``E_prostate``, the paper's 100).

    Boundaries (:data:`PELVIS_FACET_TAGS`): forces only on the cavities of the bladder and
    the rectum (``bladder_cavity``, ``rectum_cavity``: the paper's "forces only on the
    boundaries of the bladder and the rectum"); the pelvic ``bone`` fixed; the ``body``
    contour free. Moving surfaces: ``prostate``, ``bladder``, ``bladder_cavity``,
    ``rectum``, ``rectum_cavity`` (bone and body are not: fixed, and far from the organs).

    The scene declares no non-reference subdomain with a fixed E (every non-reference
    subdomain is estimated), so by default the walls are tissue. ``separate_walls`` gives them
    their own subdomains ``bladder_wall`` (tag 3) and ``rectum_wall`` (tag 4), E = E_tissue
    as initial guess — and then estimated too.

    Args:
        E_tissue, E_prostate, nu: Materials (ν: :data:`PELVIS_NU`).
        organ_size, far_size, wall_thickness, wall_cells, separate_walls:
            ``pelvis_phantom`` builder parameters (cm).
        msh_file: A ``.msh`` file to use instead of the builder.
        base_dir: Directory that a relative ``msh_file`` is resolved against.
    """
    if msh_file is None:
        params: dict[str, Any] = {"organ_size": organ_size, "far_size": far_size,
                                  "wall_thickness": wall_thickness, "wall_cells": wall_cells}
        if separate_walls:
            params["separate_walls"] = True
        spec = MeshSpec(builder="pelvis_phantom", params=params)
    else:
        spec = MeshSpec(file=msh_file)
    subs = [Subdomain(tag=PELVIS_CELL_TAGS["tissue"], name="tissue", E=E_tissue, nu=nu,
                      reference=True),
            Subdomain(tag=PELVIS_CELL_TAGS["prostate"], name="prostate", E=E_prostate, nu=nu)]
    if separate_walls:
        subs += [Subdomain(tag=PELVIS_CELL_TAGS[n], name=n, E=E_tissue, nu=nu)
                 for n in ("bladder_wall", "rectum_wall")]
    roles = {"bladder_cavity": "force", "rectum_cavity": "force", "bone": "fixed"}
    bnds = tuple(Boundary(tag=tag, name=name, role=roles.get(name, "free"),
                          moving=name not in ("bone", "body"))
                 for name, tag in PELVIS_FACET_TAGS.items())
    return Scene(name="pelvis_phantom", subdomains=tuple(subs), boundaries=bnds, mesh=spec,
                 base_dir=base_dir)


def two_spheres(comm: MPI.Comm, *, mesh_size: float = 0.5, inner_radius: float = 3.0,
                outer_radius: float = 3.75, msh_file: Path | str | None = None) -> MeshData:
    """Mesh of the two-sphere scene. Collective."""
    return build("two_spheres", comm, msh_file=msh_file, mesh_size=mesh_size,
                 inner_radius=inner_radius, outer_radius=outer_radius)


def cached_msh(builder: str, directory: Path | str | None = None, **params: Any) -> Path:
    """Path of a ``.msh`` file for (builder, params), written once on rank 0 of COMM_WORLD.

    Used to give serial and parallel runs the *same* mesh. Collective on COMM_WORLD.
    """
    comm = MPI.COMM_WORLD
    directory = Path(directory or tempfile.gettempdir()) / "femreg_meshes"
    key = "_".join(f"{k}{params[k]}" for k in sorted(params))
    path = directory / f"{builder}_{key}.msh"
    with collective(comm, f"writing {str(path)!r}"):
        if comm.rank == 0 and not path.is_file():
            tmp = path.with_suffix(f".{MPI.Get_processor_name()}.tmp.msh")
            write_msh(builder, tmp, **params)
            tmp.replace(path)
    return path
