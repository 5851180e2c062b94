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

__all__ = ["BUILDERS", "MeshData", "build", "cached_msh", "check_gmsh_model", "check_tags",
           "for_scene", "layered_box_scene",
           "load", "two_spheres", "two_spheres_scene", "write_msh"]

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


BUILDERS: dict[str, Callable[..., None]] = {"two_spheres": _two_spheres_model,
                                            "layered_box": _layered_box_model}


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
    try:
        with collective(comm, f"mesh builder {builder!r}"):
            if comm.rank == 0:
                _gmsh_start()
                gmsh.model.add(builder)
                try:
                    BUILDERS[builder](**params)
                except TypeError as e:  # unknown or missing builder parameters
                    raise SceneError(f"mesh builder {builder!r}: {e}") from None
                check_gmsh_model(f"mesh builder {builder!r}")
                if msh_file is not None:
                    _write_current(msh_file)
    except FemregError:
        _gmsh_stop(comm)
        raise
    return _distribute(comm)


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
    for _, tag in vols:
        types, _, nodes = gmsh.model.mesh.getElements(3, tag)
        for etype, enodes in zip(types, nodes):
            if int(etype) != 4:
                name = gmsh.model.mesh.getElementProperties(int(etype))[0]
                raise SceneError(f"{where}: volume {tag} has {name} elements; expected linear "
                                 "tetrahedra only")
            T = np.asarray(enodes, dtype=np.int64).reshape(-1, 4)
            for a, b, c in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
                faces.update(map(tuple, np.sort(T[:, [a, b, c]], axis=1).tolist()))
    for _, g in gmsh.model.getPhysicalGroups(2):
        name = gmsh.model.getPhysicalName(2, g) or str(g)
        for ent in gmsh.model.getEntitiesForPhysicalGroup(2, g):
            types, _, nodes = gmsh.model.mesh.getElements(2, int(ent))
            for etype, enodes in zip(types, nodes):
                if int(etype) != 2:
                    raise SceneError(f"{where}: physical surface {name!r} has elements of type "
                                     f"{int(etype)}; expected linear triangles")
                Tri = np.sort(np.asarray(enodes, dtype=np.int64).reshape(-1, 3), axis=1)
                off = sum(1 for t in map(tuple, Tri.tolist()) if t not in faces)
                if off:
                    raise SceneError(f"{where}: physical surface {name!r} has {off} triangle(s) "
                                     "that are no face of the volume mesh")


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
    except FemregError:
        _gmsh_stop(comm)
        raise
    return _distribute(comm)


def write_msh(builder: str, path: Path | str, **params: Any) -> Path:
    """Run a builder and only write its ``.msh`` file (serial, no DOLFINx mesh)."""
    path = Path(path)
    _gmsh_start()
    try:
        gmsh.model.add(builder)
        BUILDERS[builder](**params)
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
